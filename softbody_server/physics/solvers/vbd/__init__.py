"""Vertex Block Descent: backward Euler for stiff bodies at a fixed, small cost per step."""

from softbody_server.physics.solvers.vbd.integrator import VBD
from softbody_server.physics.solvers.vbd.solver import DEFAULT_ITERATIONS, VBDSolver

__all__ = ["DEFAULT_ITERATIONS", "VBD", "VBDSolver"]
