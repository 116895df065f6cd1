"""What a step reports: :class:`StepStats`, and the watchdog's :class:`WatchdogEvent` and check."""

from __future__ import annotations

from dataclasses import dataclass, field

from softbody_server.physics.kernels import checks as kn

DIVERGED_POSITION = 1e6  # [m] a coordinate beyond this counts as diverged


@dataclass
class StepStats:
    """What one :meth:`Simulator.step` call did."""

    frames: int = 0
    substeps: int = 0  # integrator steps per frame
    steps: int = 0  # integrator steps in this call
    sim_time: float = 0.0  # [s] simulated time advanced
    wall_ms: float = 0.0
    real_time_factor: float = 0.0  # simulated / wall time
    paused: bool = False
    events: list = field(default_factory=list)  # watchdog events raised in this call
    cg_iterations: int = 0  # implicit: PCG iterations of the last step


@dataclass
class WatchdogEvent:
    time: float  # [s] simulated time of the last good frame
    cause: str
    integrator: str
    dt: float
    substeps: int
    params: dict

    def __str__(self) -> str:
        p = self.params
        return (
            f"t={self.time:.3f}s: {self.cause} ({self.integrator}, dt={self.dt:g}s, "
            f"substeps={self.substeps}, k={p['stiffness']:g}, b={p['damping']:g}, "
            f"m={p['particle_mass']:g}); restored the last good state and paused"
        )


def check(state) -> str | None:
    """Why ``state`` is not acceptable (NaN/Inf or diverged), or None."""
    code = kn.check_state(state.x, state.v, DIVERGED_POSITION)
    if code == 1:
        return "non-finite position or velocity (NaN/Inf)"
    if code == 2:
        return f"diverged (a coordinate beyond {DIVERGED_POSITION:g} m)"
    return None
