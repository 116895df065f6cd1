"""The ``vbd`` solver as the simulator steps it: :class:`VBDSolver` fed from the step arrays."""

from __future__ import annotations

import copy

import numpy as np

from softbody_server.physics.kernels import springs as kn
from softbody_server.physics.solvers.base import Solver, StepArrays, project_obstacles
from softbody_server.physics.solvers.vbd.solver import VBDSolver
from softbody_server.physics.state import State


class VBD(Solver):
    """Backward Euler by Vertex Block Descent; :attr:`vbd` is the :class:`VBDSolver` that owns
    the colouring, the spring table and the scratch."""

    name = "vbd"

    def __init__(self, model):
        super().__init__(model)
        self.vbd = VBDSolver(model)

    def update(self, model) -> None:
        super().update(model)
        self.vbd.update(model)

    def one(self, s: State, o: State, a: StepArrays, h: float) -> None:
        solver = self.vbd
        if solver.model is not a.model:
            solver.update(a.model)
        c = a.c
        e = a.effects
        vol = a.volume  # inside the solve (its energy in the minimised potential)
        # the contacts likewise: their pass at the step's start only keeps the pair list and
        # the friction anchors (its forces are not used)
        con = next((t for t in a.terms if t.kind == "contacts"), None)
        if con is not None:
            con.h = h
            con.with_external(s.x, s.v, s.f_ext, a.parallel)
        others = tuple(t for t in a.terms if t is not vol and t is not con)
        if others:  # any other force term at the step's start, as external forces
            s = copy.copy(s)
            f = s.f_ext
            for t in others:
                t.h = h
                f = t.with_external(s.x, s.v, f, a.parallel)
            s.f_ext = f
        solver.step(
            s, o, h,
            k=float(c[kn.C_K]),
            b=float(c[kn.C_B]) if e.damping else 0.0,
            mass=1.0 / float(c[kn.C_INV_M]),
            gravity=np.asarray(c[kn.C_GX : kn.C_GZ + 1], np.float64) if e.gravity else np.zeros(3),
            global_force=(
                np.asarray(c[kn.C_FX : kn.C_FZ + 1], np.float64) if e.global_force else np.zeros(3)
            ),
            drag=float(c[kn.C_DRAG]) if e.drag else 0.0,
            vmax=float(a.vmax) if e.clamp else 0.0,
            floor=(a.floor[0], a.floor[1]) if a.floor is not None else None,
            volume=vol,
            contacts=con,
        )  # fmt: skip
        self.last_iterations = solver.iterations
        project_obstacles(a, o, h, False)
