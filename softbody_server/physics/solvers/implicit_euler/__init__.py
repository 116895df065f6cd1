"""The ``implicit-euler`` solver (backward Euler by matrix-free PCG, see :mod:`.solver`)."""

from softbody_server.physics.solvers.implicit_euler.solver import ImplicitEuler

__all__ = ["ImplicitEuler"]
