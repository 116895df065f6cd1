"""Mass-spring physics: builder -> model, state, control (forces), compiled kernels, solvers
and the :class:`Simulator` facade that steps them (see docs/architecture.md)."""

from softbody_server.params import INTEGRATORS
from softbody_server.physics.builder import ModelBuilder
from softbody_server.physics.control import Control
from softbody_server.physics.model import Model
from softbody_server.physics.simulator import Params, Simulator, StepStats, WatchdogEvent
from softbody_server.physics.state import State

__all__ = [
    "INTEGRATORS",
    "Control",
    "Model",
    "ModelBuilder",
    "Params",
    "Simulator",
    "State",
    "StepStats",
    "WatchdogEvent",
]
