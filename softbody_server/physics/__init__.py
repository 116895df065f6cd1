"""Mass-spring physics: builder -> model, state, control (forces), compiled kernels, solvers
and the :class:`Simulator` facade that steps them (see docs/architecture.md).

The names below are imported on first use, so that ``softbody_server.params`` can read the
solver registry (``physics.solvers.REGISTRY``) without loading numba.
"""

from __future__ import annotations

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

_LAZY = {
    "INTEGRATORS": "softbody_server.params",
    "Control": "softbody_server.physics.control",
    "Model": "softbody_server.physics.model",
    "ModelBuilder": "softbody_server.physics.builder",
    "Params": "softbody_server.params",
    "Simulator": "softbody_server.physics.simulator",
    "State": "softbody_server.physics.state",
    "StepStats": "softbody_server.physics.watchdog",
    "WatchdogEvent": "softbody_server.physics.watchdog",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'softbody_server.physics' has no attribute {name!r}")
