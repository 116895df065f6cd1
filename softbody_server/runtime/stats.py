"""The loop's stats window and rest detection (:class:`StatsWindow`, mixed into the simulation
loop): the :class:`~softbody_server.runtime.frames.LoopStats` snapshot refreshed about twice a
second, and whether the body has come to rest (frames pause until the next command)."""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np

from softbody_server.runtime.contract import Simulated
from softbody_server.runtime.frames import LoopStats

log = logging.getLogger("softbody.server")

#: [s] how often the loop looks for new threads (kernel workers, viewers'), for the slot budget
REFRESH_THREADS_S = 5.0


def _max_speed(sim: Simulated) -> float:
    """The fastest particle's speed [m/s], in plain numpy: a reduction over a few thousand
    particles is microseconds serially, while a parallel kernel launch can wait milliseconds for
    busy worker threads."""
    v = np.asarray(sim.velocities)
    if v.size == 0:
        return 0.0
    axis = 1 if v.shape[-1] == 3 else 0  # (P, 3) or the kernels' (3, P)
    return float(np.sqrt(np.einsum("ij,ij->" + "ij"[1 - axis], v, v).max()))


class StatsWindow:
    """Mixed into :class:`~softbody_server.runtime.loop.SimulationLoop` (its counters and
    window accumulators); runs on the simulation thread."""

    def _check_rest(self, sim) -> None:
        now = time.perf_counter()
        if _max_speed(sim) < self.rest_speed:
            if self._rest_since is None:
                self._rest_since = now
            elif not self.at_rest and now - self._rest_since >= self.rest_seconds:
                self.at_rest = True
                self._dirty = True  # one last frame with the final state
                log.info("body at rest: frames paused until the next command")
        else:
            self._end_rest()

    def _end_rest(self) -> None:
        self._rest_since = None
        if self.at_rest:
            self.at_rest = False
            log.info("body moving again: frames resume")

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
        # A parallel kernel's pool starts with its first use, a viewer's threads when it
        # connects: looked for every few seconds (listing the threads releases the GIL, and
        # taking it back from a busy viewer thread can cost this thread a switch interval).
        if now - getattr(self, "_threads_seen", -REFRESH_THREADS_S) >= REFRESH_THREADS_S:
            self._threads_seen = now
            if self.budget.refresh_workers():
                self._renice(self.budget.worker_tids)
        self._win_start = now
        self._win_missed0 = self._missed
        self._win_steps = self._win_published = 0
        self._win_sim_time = 0.0
        self._win_step_ms = []
        self._win_frame_ms = []
        if self.log_every > 0 and now - self._last_log >= self.log_every:
            self._last_log = now
            log.info("%s", self.stats.summary())
