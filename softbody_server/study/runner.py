"""Run one case with one integrator / frame step / substep choice and record what the study needs.

Only :meth:`Simulator.step` is inside the timed region, so ``cost_ms_per_s`` (wall milliseconds
per simulated second) is what the simulation itself costs, not the bookkeeping around it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from softbody_server.study.cases import Case

EXPLODED = 10.0  # a particle this many body sizes from its rest position: the run blew up


@dataclass
class Run:
    """The record of one run (arrays are float64)."""

    case: str
    integrator: str
    dt: float  # [s] frame step
    substeps_option: object  # what was asked: int or "auto"
    substeps: int  # what the simulator used
    stable: bool = True
    failure: str = ""  # the watchdog's cause or "exploded"
    simulated: float = 0.0  # [s]
    wall_s: float = 0.0  # [s] inside Simulator.step only
    samples: np.ndarray | None = None  # (T, P, 3) [m], NaN where not reached
    sample_times: tuple = ()
    energy_times: np.ndarray | None = None  # (E,) [s]
    energy: np.ndarray | None = None  # (E,) total energy [J]
    mechanical: np.ndarray | None = None  # (E,) kinetic + spring [J]
    work: np.ndarray | None = None  # (E,) work done by external (scripted) forces [J]
    separation: np.ndarray | None = None  # (F,) spring case: |x1 - x0| per frame [m]
    final: np.ndarray | None = None  # (P, 3) final positions [m]
    events: list = field(default_factory=list)

    @property
    def cost_ms_per_s(self) -> float:
        """Wall milliseconds per simulated second."""
        return 1e3 * self.wall_s / self.simulated if self.simulated > 0 else math.nan

    @property
    def h(self) -> float:
        """Integrator step [s]."""
        return self.dt / self.substeps


def run_case(
    case: Case,
    integrator: str,
    dt: float,
    substeps=1,
    *,
    energy_every: float = 0.005,
    record_separation: bool = False,
    frame=None,
) -> Run:
    """Step ``case`` for ``case.seconds`` and record samples, energy and cost.

    Parameters
    ----------
    dt : float
        Frame step [s] (≤ 0.01); every sample time must be a multiple of it.
    substeps : int or "auto"
        Integrator steps per frame.
    energy_every : float
        Simulated seconds between energy samples [s] (at least every frame).
    frame : callable, optional
        ``frame(sim)`` advances one frame instead of ``sim.step()`` (the compiled reference).
    """
    sim = case.simulator(integrator, dt, substeps)
    run = Run(case.name, integrator, dt, substeps, sim.substep_count())
    frames = int(round(case.seconds / dt))
    sample_frame = {int(round(t / dt)): i for i, t in enumerate(case.sample_times)}
    P = sim.model.particle_count
    samples = np.full((len(case.sample_times), P, 3), np.nan)
    every = max(1, int(round(energy_every / dt)))
    e_t, e_tot, e_mech, e_work = [], [], [], []
    separation = np.full(frames + 1, np.nan) if record_separation else None
    rest = sim.model.rest_positions
    limit = EXPLODED * case.size

    def record_energy(t, work):
        e = sim.energy()
        e_t.append(t)
        e_tot.append(e["total"])
        e_mech.append(e["kinetic"] + e["spring"])
        e_work.append(work)

    work = 0.0
    record_energy(0.0, 0.0)
    if separation is not None:
        x = sim.state.x
        separation[0] = math.dist(x[:, 0], x[:, 1])
    forced = bool(case.scene.effects.forces)
    x_before = np.empty_like(sim.state.x)
    for f in range(1, frames + 1):
        if forced:
            np.copyto(x_before, sim.state.x)
        t0 = time.perf_counter()
        if frame is None:
            stats = sim.step()
            failed = bool(stats.events) or sim.paused
        else:
            frame(sim)
            failed = not np.isfinite(sim.state.x).all()
            stats = None
        run.wall_s += time.perf_counter() - t0
        if failed:
            run.stable = False
            run.failure = str(stats.events[0].cause) if stats and stats.events else "non-finite"
            run.events = [str(e) for e in sim.events]
            break
        run.simulated = f * dt
        x = sim.state.x
        if forced:
            # the scripted force is constant over a frame: its work is exactly F · Δx
            work += float(np.sum(sim.state.f_ext * (x - x_before)))
        if separation is not None:
            separation[f] = math.dist(x[:, 0], x[:, 1])
        if f in sample_frame:
            samples[sample_frame[f]] = sim.positions
        if f % every == 0 or f == frames:
            record_energy(f * dt, work)
        if f % 10 == 0 and np.abs(sim.positions - rest).max() > limit:
            run.stable = False
            run.failure = f"exploded (a particle moved more than {EXPLODED:g} body sizes)"
            break
    run.samples = samples
    run.sample_times = case.sample_times
    run.energy_times = np.asarray(e_t)
    run.energy = np.asarray(e_tot)
    run.mechanical = np.asarray(e_mech)
    run.work = np.asarray(e_work)
    run.separation = separation
    run.final = np.array(sim.positions, dtype=np.float64)
    return run


def position_error(run: Run, reference: np.ndarray, size: float) -> float:
    """Largest (over sample times) RMS particle distance to ``reference``, divided by ``size``.

    ``reference``: ``(T, P, 3)`` [m] at the run's sample times. NaN for an unstable run.
    """
    if not run.stable:
        return math.nan
    d = np.linalg.norm(run.samples - reference, axis=2)  # (T, P)
    return float(np.sqrt((d * d).mean(axis=1)).max() / size)


def energy_gain(run: Run) -> float:
    """Largest energy created: max_t (E(t) − E(0) − W(t)), divided by the largest mechanical
    energy seen (kinetic + spring). ≤ 0 for a run that never creates energy."""
    if run.energy is None or run.energy.size == 0:
        return math.nan
    gain = run.energy - run.energy[0] - run.work
    scale = max(float(np.abs(run.mechanical).max()), float(np.abs(run.work).max()), 1e-300)
    return float(gain.max() / scale)


def energy_drift(run: Run) -> float:
    """Undamped case: max_t |E(t) − E(0)| / E(0)."""
    e0 = run.energy[0]
    return float(np.abs(run.energy - e0).max() / abs(e0))
