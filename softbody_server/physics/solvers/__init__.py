"""The integrators, one package each: a solver object built from the model that owns its
scratch and steps ``step(state_in, state_out, arrays, h, n=1) -> swapped`` (see :mod:`.base`).

Adding an integrator: a package ``solvers/<name>/`` with a :class:`~.base.Solver` subclass, one
line in :data:`REGISTRY`, and its name in ``params.INTEGRATORS`` (the schema's choices; a test
keeps the two equal). ``auto`` (:mod:`.auto`) is not a solver: it picks one of these.
"""

from __future__ import annotations

from softbody_server.physics.solvers.base import Solver, StepArrays
from softbody_server.physics.solvers.explicit import SemiImplicitEuler, Verlet
from softbody_server.physics.solvers.implicit_euler import ImplicitEuler
from softbody_server.physics.solvers.rk4 import RK4
from softbody_server.physics.solvers.vbd import VBD

#: integrator name -> solver class, in ``params.INTEGRATORS`` order
REGISTRY: dict[str, type[Solver]] = {
    "semi-implicit-euler": SemiImplicitEuler,
    "verlet": Verlet,
    "rk4": RK4,
    "implicit-euler": ImplicitEuler,
    "vbd": VBD,
}


def make(name: str, model) -> Solver:
    """A new solver ``name`` (a key of :data:`REGISTRY`) for ``model``."""
    return REGISTRY[name](model)


def follow(cache: dict[str, Solver], name: str, model) -> Solver:
    """The solver ``name`` from ``cache`` (made there on first use), following ``model``."""
    solver = cache.get(name)
    if solver is None:
        solver = cache[name] = make(name, model)
    elif solver.model is not model:
        solver.update(model)
    return solver


__all__ = ["REGISTRY", "Solver", "StepArrays", "follow", "make"]
