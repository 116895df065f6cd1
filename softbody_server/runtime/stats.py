"""The loop's stats window (:class:`StatsWindow`, mixed into the simulation loop): the
:class:`~softbody_server.runtime.frames.LoopStats` snapshot refreshed about twice a second."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from softbody_server.runtime.frames import LoopStats

log = logging.getLogger("softbody.server")


class StatsWindow:
    """Mixed into :class:`~softbody_server.runtime.loop.SimulationLoop` (its counters and
    window accumulators); runs on the simulation thread."""

    def _update_stats(self, now: float, *, force: bool = False) -> None:
        span = now - self._win_start
        if span < 0.5 and not force:
            return
        if span < 0.2:  # too short for rates: refresh only the totals
            self.stats = dataclasses.replace(
                self.stats,
                missed_deadlines=self._missed,
                missed_fraction=self._missed / max(1, self._steps),
                skipped_steps=self._skipped,
                stalls=self._stalls,
                steps=self._steps,
            )
            return
        sim = self.simulator
        topo = self._topology
        steps = self._win_step_ms
        with self._subs_lock:
            n_subs = len(self._subs)
        self.stats = LoopStats(
            particles=topo.particle_count if topo else 0,
            springs=topo.spring_count if topo else 0,
            vertices=topo.vertex_count if topo else 0,
            step_ms=float(np.median(steps)) if steps else 0.0,
            step_ms_max=float(np.max(steps)) if steps else 0.0,
            physics_hz=self._win_steps / span,
            target_hz=self.rate,
            missed_deadlines=self._missed,
            missed_fraction=self._missed / max(1, self._steps),
            missed_recent=(self._missed - self._win_missed0) / max(1, self._win_steps),
            missed_unexplained=self.budget.missed - self.budget.explained,
            skipped_steps=self._skipped,
            stalls=self._stalls,
            steps=self._steps,
            stream_fps=self._win_published / span,
            frame_ms=float(np.median(self._win_frame_ms)) if self._win_frame_ms else 0.0,
            real_time_factor=self._win_sim_time / span,
            watchdog_events=len(sim.events),
            events=tuple(str(e) for e in sim.events),  # a few, twice a second
            sim_time=float(sim.time),
            at_rest=self.at_rest,
            paused=bool(sim.paused),
            subscribers=n_subs,
        )
        self.budget.refresh_workers()  # a parallel kernel's pool starts with its first use
        self._win_start = now
        self._win_missed0 = self._missed
        self._win_steps = self._win_published = 0
        self._win_sim_time = 0.0
        self._win_step_ms = []
        self._win_frame_ms = []
        if self.log_every > 0 and now - self._last_log >= self.log_every:
            self._last_log = now
            log.info("%s", self.stats.summary())
