"""The integrators, one package each: a solver object built from the model that owns its
scratch and steps ``step(state_in, state_out, arrays, h, n=1) -> swapped`` (see :mod:`.base`).

Adding an integrator: a package ``solvers/<name>/`` with a :class:`~.base.Solver` subclass and
one line in :data:`REGISTRY`; the schema's choices (``params.INTEGRATORS``, ``IMPLICIT``), the
scene parser, ``set_params``, the viewers' lists and the README table follow from it. ``auto``
(:mod:`.auto`) is not a solver: it picks one of these. This module imports no solver (and no
numba) until one is made, so ``params`` reads the registry cheaply.
"""

from __future__ import annotations

import importlib

#: integrator name -> (its Solver class as "module:Class", unconditionally stable: one step per
#: frame under "auto" substeps), in the order the viewers list them
REGISTRY: dict[str, tuple[str, bool]] = {
    "semi-implicit-euler": ("softbody_server.physics.solvers.explicit:SemiImplicitEuler", False),
    "verlet": ("softbody_server.physics.solvers.explicit:Verlet", False),
    "rk4": ("softbody_server.physics.solvers.rk4:RK4", False),
    "implicit-euler": ("softbody_server.physics.solvers.implicit_euler:ImplicitEuler", True),
    "vbd": ("softbody_server.physics.solvers.vbd:VBD", True),
}


def solver_class(name: str) -> type:
    """The :class:`~.base.Solver` subclass registered as ``name``."""
    module, cls = REGISTRY[name][0].split(":")
    return getattr(importlib.import_module(module), cls)


def make(name: str, model):
    """A new solver ``name`` (a key of :data:`REGISTRY`) for ``model``."""
    return solver_class(name)(model)


def follow(cache: dict, name: str, model):
    """The solver ``name`` from ``cache`` (made there on first use), following ``model``."""
    solver = cache.get(name)
    if solver is None:
        solver = cache[name] = make(name, model)
    elif solver.model is not model:
        solver.update(model)
    return solver


__all__ = ["REGISTRY", "follow", "make", "solver_class"]
