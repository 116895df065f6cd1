"""The explicit solvers ``semi-implicit-euler`` and ``verlet`` (one fused kernel, see
:mod:`.solver`)."""

from softbody_server.physics.solvers.explicit.solver import SemiImplicitEuler, Verlet

__all__ = ["SemiImplicitEuler", "Verlet"]
