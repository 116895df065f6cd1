"""The explicit solvers: one fused compiled step (forces + update, :mod:`.kernel`) per launch.

- ``semi-implicit-euler``: v+ = v + h a(x, v), x+ = x + h v+ (the thesis's "Euler");
- ``verlet``: x+ = (2 - f) x - (1 - f) x- + h² a (the thesis's form, friction fraction f).

Both share one package because they share one kernel: the update is a compile-time branch of
the same loop over blocks, so the spring loop, the floor rule and the clamp are written once and
each scheme's machine code has only its own update.
"""

from __future__ import annotations

import numba
import numpy as np

from softbody_server.physics.kernels import springs as kn
from softbody_server.physics.kernels.threads import CHUNK, ThreadTuner, run_tuned
from softbody_server.physics.solvers.base import Solver, StepArrays, project_obstacles
from softbody_server.physics.solvers.explicit.kernel import explicit_step_kernel
from softbody_server.physics.state import State
from softbody_server.physics.volume import placeholder_step_arrays


class FusedSolver(Solver):
    """A fused explicit scheme (``scheme`` is the kernel's: ``"euler"`` or ``"verlet"``)."""

    scheme = ""

    def __init__(self, model):
        super().__init__(model)
        self.tuner: ThreadTuner | None = None  # made on the first parallel launch
        self._no_volume: tuple | None = None  # placeholder volume arguments (no term)
        self._vscratch = None  # (nblocks, 3, BLOCK) external + volume forces of each block

    def _launch(self, ker, args, n: int) -> None:
        """Call the step's parallel kernel (``n`` substeps) on the tuned thread count."""
        if self.tuner is None:
            self.tuner = ThreadTuner(numba.get_num_threads())
        run_tuned(self.tuner, True, ker, args, CHUNK, steps=n)

    def _volume_args(self, a: StepArrays) -> tuple:
        """The fused volume term's kernel arguments (:attr:`VolumeTerm.step_arrays` and the
        block scratch), or small placeholders when the scene has none."""
        vol = a.volume
        if vol is None:
            if self._no_volume is None or self._no_volume[2].dtype != a.scratch.dtype:
                self._no_volume = (*placeholder_step_arrays(a.scratch.dtype), a.scratch[:1])
            return self._no_volume
        vs = self._vscratch
        if vs is None or vs.shape != a.scratch.shape or vs.dtype != a.scratch.dtype:
            self._vscratch = np.zeros_like(a.scratch)
        return (*vol.step_arrays, self._vscratch)

    def step(self, s: State, o: State, a: StepArrays, h: float, n: int = 1) -> bool:
        a.c[kn.C_H] = h
        vol = a.volume
        ker = explicit_step_kernel(self.scheme, a.effects, a.model.dtype.name, a.parallel,
                                   vol is not None)  # fmt: skip
        m = a.model
        va = self._volume_args(a)
        others = tuple(t for t in a.terms if t is not vol)  # the volume term is in the kernel
        if others or a.obstacles is not None:
            # the other terms' forces change within the frame, obstacles act after every
            # substep: one launch a substep
            for i in range(n):
                src, dst = (s, o) if i % 2 == 0 else (o, s)
                f = src.f_ext
                for t in others:
                    t.h = h
                    f = t.with_external(src.x, src.v, f, a.parallel)
                args = (src.x, src.v, src.x_prev, *m.topology, m.frozen, f, a.c, a.scratch,
                        dst.x, dst.v, dst.x_prev, 1, *va)  # fmt: skip
                self._launch(ker, args, 1) if a.parallel else ker(*args)
                project_obstacles(a, dst, h, self.scheme == "verlet")
            return n % 2 == 1
        args = (s.x, s.v, s.x_prev, *m.topology, m.frozen, s.f_ext, a.c, a.scratch, o.x, o.v,
                o.x_prev, n, *va)  # fmt: skip
        if a.parallel:
            self._launch(ker, args, n)
        else:
            ker(*args)
        return n % 2 == 1

    def warm_up(self, s: State, o: State, a: StepArrays) -> None:
        """Compile the kernel with and without a local force (a push or a pick)."""
        m = a.model
        va = self._volume_args(a)
        for lf in (False, True):
            eff = a.effects._replace(local_force=lf)
            ker = explicit_step_kernel(self.scheme, eff, m.dtype.name, a.parallel,
                                       a.volume is not None)  # fmt: skip
            ker(s.x, s.v, s.x_prev, *m.topology, m.frozen, s.f_ext, a.c, a.scratch, o.x, o.v,
                o.x_prev, 0, *va)  # fmt: skip


class SemiImplicitEuler(FusedSolver):
    """v+ = v + h a(x, v), x+ = x + h v+."""

    name = "semi-implicit-euler"
    scheme = "euler"


class Verlet(FusedSolver):
    """x+ = (2 - f) x - (1 - f) x- + h² a."""

    name = "verlet"
    scheme = "verlet"
