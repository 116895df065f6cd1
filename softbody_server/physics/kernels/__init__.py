"""Compiled pieces shared by the solvers, each written once.

- :mod:`.springs`: the spring loop (block/run layout, SIMD), the coefficient indices ``C_*``, the
  compile-time :class:`~.springs.Effects`, and the acceleration kernel ``a(x, v)``;
- :mod:`.contact`: the floor rule and the speed clamp as passes over a state;
- :mod:`.checks`: the watchdog's state check, the largest speed, spring lengths;
- :mod:`.outputs`: the energy's terms, the springs' and particles' stress (``Outputs``);
- :mod:`.threads`: one or all threads for a parallel launch, from measured times.

A solver's own kernels live in its package (``physics/solvers/<integrator>/``).
"""
