"""The ``rk4`` solver (classical Runge-Kutta, floor contact inside every stage)."""

from softbody_server.physics.solvers.rk4.solver import RK4

__all__ = ["RK4"]
