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

    def _launch(self, ker, args, n: int, single: tuple | None) -> None:
        """Call the step's parallel kernel (``n`` substeps) on the tuned thread count (on one
        thread: ``single``'s kernel and arguments where given, see :meth:`_kernels`)."""
        if self.tuner is None:
            self.tuner = ThreadTuner(numba.get_num_threads())
        run_tuned(self.tuner, True, ker, args, CHUNK, steps=n, single=single)

    def _kernels(self, a: StepArrays, effects) -> tuple:
        """``(kernel, volume arguments, one-thread variant or None)`` for a step. With the
        volume term, a serial step and a parallel one on one thread take the kernel whose
        blocks compute their own cells in order (``order``: the gradients stay in L2), where
        the layout allows it (:attr:`VolumeTerm.cptr`); the parallel kernel on more threads
        computes every cell first. The results are the same (the same arithmetic)."""
        vol, dt, PAR = a.volume, a.model.dtype.name, a.parallel
        if vol is None:
            if self._no_volume is None or self._no_volume[2].dtype != a.scratch.dtype:
                self._no_volume = (*placeholder_step_arrays(a.scratch.dtype), a.scratch[:1])
            return explicit_step_kernel(self.scheme, effects, dt, PAR), self._no_volume, None
        vs = self._vscratch
        if vs is None or vs.shape != a.scratch.shape or vs.dtype != a.scratch.dtype:
            self._vscratch = vs = np.zeros_like(a.scratch)
        order = vol.cptr is not None
        one = None
        if PAR and order:
            k1 = explicit_step_kernel(self.scheme, effects, dt, False, True, False, True)
            one = (k1, (*vol.fused_arrays(True), vs))
        ker = explicit_step_kernel(self.scheme, effects, dt, PAR, True, order=order)
        return ker, (*vol.fused_arrays(order and not PAR), vs), one

    def _volume_args(self, a: StepArrays) -> tuple:
        """The volume arguments of :meth:`_kernels`'s kernel (placeholders without the term)."""
        return self._kernels(a, a.effects)[1]

    def step(self, s: State, o: State, a: StepArrays, h: float, n: int = 1) -> bool:
        a.c[kn.C_H] = h
        vol = a.volume
        ker, va, one = self._kernels(a, a.effects)
        m = a.model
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
                head = (src.x, src.v, src.x_prev, *m.topology, m.frozen, f, a.c, a.scratch,
                        dst.x, dst.v, dst.x_prev, 1)  # fmt: skip
                self._run(ker, head, va, one, 1, a.parallel)
                project_obstacles(a, dst, h, self.scheme == "verlet")
            return n % 2 == 1
        head = (s.x, s.v, s.x_prev, *m.topology, m.frozen, s.f_ext, a.c, a.scratch, o.x, o.v,
                o.x_prev, n)  # fmt: skip
        self._run(ker, head, va, one, n, a.parallel)
        return n % 2 == 1

    def _run(self, ker, head, va, one, n: int, parallel: bool) -> None:
        if not parallel:
            ker(*head, *va)
            return
        single = None if one is None else (one[0], (*head, *one[1]))
        self._launch(ker, (*head, *va), n, single)

    def warm_up(self, s: State, o: State, a: StepArrays) -> None:
        """Compile the kernel with and without a local force (a push or a pick)."""
        m = a.model
        for lf in (False, True):
            ker, va, one = self._kernels(a, a.effects._replace(local_force=lf))
            head = (s.x, s.v, s.x_prev, *m.topology, m.frozen, s.f_ext, a.c, a.scratch, o.x,
                    o.v, o.x_prev, 0)  # fmt: skip
            for k, v in ((ker, va),) if one is None else ((ker, va), one):
                k(*head, *v)


class SemiImplicitEuler(FusedSolver):
    """v+ = v + h a(x, v), x+ = x + h v+."""

    name = "semi-implicit-euler"
    scheme = "euler"


class Verlet(FusedSolver):
    """x+ = (2 - f) x - (1 - f) x- + h² a."""

    name = "verlet"
    scheme = "verlet"
