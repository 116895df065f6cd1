"""What every solver shares: the :class:`StepArrays` a step reads besides the state, the
:class:`Solver` interface, and the force-term, obstacle and post-step helpers.

A solver is built from the model (``solvers.make(name, model)``), owns its scratch as typed
attributes, follows topology changes through :meth:`Solver.update`, and advances a state with
``step(state_in, state_out, arrays, h, n=1) -> swapped``: ``n`` (sub)steps of ``h`` [s],
ping-ponging between the two buffers; True when the result is in ``state_out`` (n odd), False
when it is back in ``state_in``. ``arrays`` is the :class:`StepArrays` bundle the simulator
refreshes whenever the model, parameters or effects change.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from softbody_server.physics.kernels import contact
from softbody_server.physics.kernels import springs as kn
from softbody_server.physics.kernels.threads import CHUNK
from softbody_server.physics.model import Model
from softbody_server.physics.state import State


@dataclass
class StepArrays:
    """What a kernel launch needs besides the state (rebuilt on model/param/effect changes)."""

    model: Model
    effects: kn.Effects
    c: np.ndarray  # (C_COUNT,) coefficients, model dtype
    scratch: np.ndarray  # (nblocks, 3, BLOCK)
    parallel: bool
    floor: tuple[float, float, float] | None  # (height [m], friction, restitution)
    vmax: float  # [m/s], 0 = off
    implicit_rtol: float = 1e-3
    implicit_max_iterations: int = 200
    # force terms, applied in this order: each ``term.with_external(X, V, f, parallel)`` returns
    # ``f`` plus its forces at (X, V) in an array it owns (volume.VolumeTerm, collide.ContactTerm)
    terms: tuple = ()
    # physics.obstacles.ObstacleSet, projected after every substep (its clock: ``time``), or None
    obstacles: object = None

    @property
    def volume(self):
        """The volume term (``[effects.volume]``) among :attr:`terms`, or None."""
        return next((t for t in self.terms if getattr(t, "kind", "") == "volume"), None)


class Solver:
    """One integrator on one model. Subclasses set ``name`` and implement :meth:`one` (a single
    step) or override :meth:`step` (a fused multi-substep launch)."""

    name = ""

    def __init__(self, model: Model):
        self.model = model
        self.last_iterations = 0  # linear-solver iterations of the last step (implicit solvers)

    def update(self, model: Model) -> None:
        """Follow a new model (a cut, a neighbourhood change): scratch sized by the topology is
        remade on next use; per-particle state (a warm start) is kept (stable indices)."""
        self.model = model

    def step(self, s: State, o: State, a: StepArrays, h: float, n: int = 1) -> bool:
        """``n`` steps of :meth:`one`, ping-ponging the buffers."""
        a.c[kn.C_H] = h  # the force terms' and obstacles' substep (no kernel here reads it)
        for i in range(n):
            if i % 2 == 0:
                self.one(s, o, a, h)
            else:
                self.one(o, s, a, h)
        return n % 2 == 1

    def one(self, s: State, o: State, a: StepArrays, h: float) -> None:
        raise NotImplementedError

    def warm_up(self, s: State, o: State, a: StepArrays) -> None:
        """Compile the variants a later force or cut may need (default: nothing extra)."""


def with_terms(a: StepArrays, x, v, f_ext, h: float):
    """External forces plus every force term's at (x, v) (``f_ext`` itself when none)."""
    f = f_ext
    for t in a.terms:
        t.h = h
        f = t.with_external(x, v, f, a.parallel)
    return f


def project_obstacles(a: StepArrays, o: State, h: float, verlet: bool) -> None:
    """The obstacles' contact rule on the state just written, at the end of a substep of ``h``."""
    obs = a.obstacles
    if obs is not None:
        obs.project(o.x, o.v, o.x_prev, a.model.frozen, h, verlet)


def acceleration(a: StepArrays, x, v, f_ext, out) -> None:
    """``out = a(x, v)`` [m/s²]: springs, damping, gravity, forces, drag and the force terms."""
    m = a.model
    if a.terms:
        f_ext = with_terms(a, x, v, f_ext, float(a.c[kn.C_H]))
    ker = kn.acceleration_kernel(a.effects, m.dtype.name, a.parallel)
    if a.parallel:
        with numba.parallel_chunksize(CHUNK):
            ker(x, v, *m.topology, m.frozen, f_ext, a.c, a.scratch, out)
    else:
        ker(x, v, *m.topology, m.frozen, f_ext, a.c, a.scratch, out)


def post(a: StepArrays, o: State) -> None:
    """After a step that does not handle them itself: speed clamp, floor, obstacles, ``x_prev``."""
    if a.effects.clamp:
        contact.clamp_speed(o.v, a.model.frozen, o.v.dtype.type(a.vmax))
    if a.floor is not None:
        t = o.x.dtype.type
        contact.project_floor(o.x, o.v, a.model.frozen, t(a.floor[0]), t(a.floor[1]),
                              t(a.floor[2]))  # fmt: skip
    project_obstacles(a, o, float(a.c[kn.C_H]), False)
    np.copyto(o.x_prev, o.x)
