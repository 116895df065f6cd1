"""Mass-spring physics: static model, changing state, compiled force kernels, integrators and
the :class:`Simulator` that steps them (see docs/architecture.md)."""

from softbody_server.physics.integrators import INTEGRATORS
from softbody_server.physics.model import Model
from softbody_server.physics.simulator import Params, Simulator, StepStats, WatchdogEvent
from softbody_server.physics.state import State

__all__ = ["INTEGRATORS", "Model", "Params", "Simulator", "State", "StepStats", "WatchdogEvent"]
