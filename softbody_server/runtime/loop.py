"""The simulation thread: fixed-rate stepping, a command queue, and published frames.

:class:`SimulationLoop` owns the :class:`~softbody_server.physics.Simulator` (which is
single-threaded) and is the only thread that ever calls it. Viewers (the viser app, the native
client endpoint) never touch the simulator: they

- **send commands** (:meth:`SimulationLoop.send` with a :mod:`~softbody_server.runtime.commands`
  dataclass; :meth:`SimulationLoop.submit` for a raw ``fn(simulator)``): applied between two
  steps, in submission order; each returns a :class:`concurrent.futures.Future`. A command that
  raises :class:`~softbody_server.errors.UserError` fails only its own future (the submitting
  viewer shows the message); the loop carries on.
- **subscribe to frames** (:meth:`SimulationLoop.subscribe`): each subscription names the outputs
  it needs (:data:`OUTPUTS`); the loop computes only the union of what the open subscriptions ask
  for, at the stream rate, and hands every subscription the newest immutable :class:`Frame`
  (older unread frames are dropped, so a slow viewer never queues work or slows the loop).

Timing: step ``k`` is due at ``t0 + k / rate`` (wall clock, ``time.perf_counter``). The loop sleeps
until the deadline (``time.sleep`` to just before it, then a short spin), counts a *missed
deadline* when a step finishes after its due time, catches up late steps one at a time (a frame
due on a late step waits for a step on time, at most one stream period more, so catch-up steps
cost only their step), and skips ahead (drops the lost steps, counted in ``skipped_steps``) when
it is more than ``max_lag`` periods behind, instead of bursting. Frames are handed to the viewers
at the end of a slot, just before the sleep (a woken viewer thread takes the GIL while this one
sleeps). :mod:`~softbody_server.runtime.budget` splits every slot by where its time went.
Commands that take long (a model reload) reset the schedule and are counted as ``stalls``, not as
missed deadlines.

The loop talks to the simulator only through :class:`~softbody_server.runtime.contract.Simulated`.
This module must not import viser or websockets: it is shared by every endpoint.
"""

from __future__ import annotations

import logging
import queue
import sys
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import Future
from types import MappingProxyType
from typing import Any

import numpy as np

from softbody_server.errors import UserError
from softbody_server.runtime import commands
from softbody_server.runtime.budget import SlotBudget, set_nice
from softbody_server.runtime.contract import Simulated, params_of
from softbody_server.runtime.frames import (  # noqa: F401 - re-exported: the loop's outputs
    ENERGY_PLOT_HZ,
    OUTPUTS,
    Frame,
    History,
    Lazy,
    LazyMesh,
    LoopStats,
    Topology,
    _frozen,
    embedded_parts,
    obstacle_offsets,
    topology_of,
)
from softbody_server.runtime.limits import ClientLimits
from softbody_server.runtime.stats import StatsWindow
from softbody_server.runtime.subscriptions import Subscription

log = logging.getLogger("softbody.server")

#: outputs a frame carries as a :class:`Lazy` of :meth:`Simulated.output_snapshot`
_LATER = frozenset({"particle_stress", "spring_stress", "energy"})


def _lazy_float32(compute: Callable[[], np.ndarray]) -> Lazy:
    return Lazy(lambda: _frozen(compute(), np.float32))


def _failed(exc: BaseException) -> Future:
    future: Future = Future()
    future.set_exception(exc)
    return future


class SimulationLoop(StatsWindow):
    """Steps one simulator at a fixed wall-clock rate on its own thread.

    Args:
        simulator: the :class:`~softbody_server.physics.Simulator` (the loop becomes its only
            caller once :meth:`start` runs).
        rate: physics steps per wall second [Hz]; one step advances ``simulator.params.dt``.
        stream_hz: frames published per wall second [Hz] (at most ``rate``).
        rest_speed: the body counts as at rest when its fastest particle is slower [m/s] ...
        rest_seconds: ... for this long [s]; then frames stop until the next command.
        max_lag: periods behind schedule after which the loop skips ahead instead of catching up.
        spin_s: the last part of each wait is a busy spin of this length [s] (sleep is coarse).
        log_every: seconds between stats log lines (0: never).
        gil_switch_s: lower Python's thread switch interval to this on :meth:`start` [s]
            (``None``: leave it). The default 5 ms lets a busy viewer thread hold the GIL for
            5 ms each time the physics thread comes back from a ``nogil`` kernel, which can eat
            half of a 10 ms period; 0.5 ms keeps that wait short.
        nice: the simulation thread's and its kernel workers' nice value (Linux; ``None``:
            leave it). Negative puts physics before the machine's other work (``-10``: about 9
            times the CPU share of a default thread when they compete); it needs
            ``CAP_SYS_NICE``: refused, the loop logs why once and runs as it is.
    """

    def __init__(
        self,
        simulator,
        *,
        rate: float = 100.0,
        stream_hz: float = 50.0,
        rest_speed: float = 1e-3,
        rest_seconds: float = 1.0,
        max_lag: int = 10,
        spin_s: float = 0.0005,
        log_every: float = 10.0,
        gil_switch_s: float | None = 0.0005,
        limits: ClientLimits | None = None,
        nice: int | None = None,
    ):
        if not (rate > 0 and np.isfinite(rate)):
            raise UserError(f"physics rate must be a positive number of Hz, got {rate}")
        if not (stream_hz > 0 and np.isfinite(stream_hz)):
            raise UserError(f"stream rate must be a positive number of Hz, got {stream_hz}")
        self.simulator = simulator
        self.rate = float(rate)
        self.period = 1.0 / self.rate
        self.publish_every = max(1, round(self.rate / min(stream_hz, self.rate)))
        #: every this many published frames a history sample keeps its frame's energy
        self.plot_every = max(1, round(self.rate / self.publish_every / ENERGY_PLOT_HZ))
        self.rest_speed = float(rest_speed)
        self.rest_seconds = float(rest_seconds)
        self.max_lag = int(max_lag)
        self.spin_s = float(spin_s)
        self.log_every = float(log_every)
        self.gil_switch_s = gil_switch_s
        #: what a viewer's request may ask of this server (None: anything the schema allows)
        self.limits = limits
        self.nice = nice
        self.nice_refused: str | None = None  # why the nice value could not be set
        self.last_substeps = 1  # integrator steps of the last frame (the step-cost prediction)

        self._commands: queue.SimpleQueue = queue.SimpleQueue()
        self._wake_event = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._subs: list[Subscription] = []
        self._subs_lock = threading.Lock()
        self._frame_index = 0
        self._version_base = 0
        # Taken here, on the constructing thread, before the loop owns the simulator: a viewer
        # built before start() reads these instead of the simulator.
        self._topology: Topology | None = topology_of(simulator, self._version())
        # The simulator's topology version last seen, and the model the topology was taken from:
        # a version change that leaves the model as it was (a Reset without cuts) keeps the
        # topology, so viewers do not rebuild their scene for it.
        self._topology_seen = self._version()
        self._topology_model = simulator.model
        self._pending: tuple | None = None  # (frame, subscriptions) to deliver before the sleep
        self._params = MappingProxyType(params_of(simulator))
        self._dirty = True  # publish a frame at the next opportunity even if at rest
        self._rest_since: float | None = None
        self.at_rest = False
        self.stats = LoopStats(target_hz=self.rate, paused=bool(simulator.paused))
        # totals
        self._steps = 0
        self._missed = 0
        self._skipped = 0
        self._stalls = 0
        self._published = 0
        self._errors = 0
        # window accumulators
        self._win_start = 0.0
        self._win_steps = 0
        self._win_missed0 = 0
        self._win_published = 0
        self._win_sim_time = 0.0
        self._win_step_ms: list[float] = []
        self._win_frame_ms: list[float] = []
        self._last_log = 0.0
        self._history = History(self.plot_every)
        #: each slot's phases split into run / CPU wait / blocked, misses by cause
        self.budget = SlotBudget()

    # ----------------------------------------------------------------- viewer side (any thread)
    def submit(self, fn: Callable[[Any], Any]) -> Future:
        """Queue ``fn(simulator)`` to run on the simulation thread between two steps.

        Commands run in submission order. The returned future holds ``fn``'s result, or its
        exception (a :class:`UserError` is the user's mistake: show it; anything else is logged).
        Any command also ends the at-rest state, so frames resume.
        """
        future: Future = Future()
        self._commands.put((fn, future))
        self._wake()
        return future

    def send(self, command: commands.Command) -> Future:
        """Queue a :mod:`~softbody_server.runtime.commands` command; the future holds its result
        (:func:`~softbody_server.runtime.commands.apply`)."""
        if isinstance(command, commands.Reload):
            return self._reload(command.build)
        if isinstance(command, commands.SetParams) and self.limits is not None:
            try:
                self.limits.check_params(command.changes, self)
            except UserError as exc:
                return _failed(exc)
        return self.submit(lambda sim: commands.apply(command, sim))

    def _reload(self, build: Callable[[], Simulated]) -> Future:
        """Build off the simulation thread (the current body keeps stepping and streaming until
        the new one is ready; a build runs no parallel kernel), then swap it in between steps.
        A failed build fails the future and keeps the current body."""
        future: Future = Future()

        def swapped(f: Future) -> None:
            if f.exception() is not None:
                future.set_exception(f.exception())
            else:
                future.set_result(f.result())

        def work() -> None:
            try:
                new = build()
                if self.limits is not None:
                    self.limits.check_body(new)
            except BaseException as exc:  # noqa: BLE001 - handed to the caller's future
                future.set_exception(exc)
                return
            self.submit(lambda _old: self._swap(new)).add_done_callback(swapped)

        threading.Thread(target=work, name="softbody-build", daemon=True).start()
        return future

    def _swap(self, new: Simulated) -> Simulated:
        self.simulator = new
        self._version_base += 1_000_000
        self._topology = None
        return new

    def subscribe(
        self, outputs: Iterable[str] = (), callback: Callable[[Frame], None] | None = None
    ) -> Subscription:
        """A new :class:`Subscription` asking for ``outputs`` (see :data:`OUTPUTS`)."""
        sub = Subscription(self, outputs, callback)
        with self._subs_lock:
            self._subs.append(sub)
        self._dirty = True
        self._wake()
        return sub

    @property
    def params(self) -> MappingProxyType:
        """The live parameters as of the last command (read-only; any thread)."""
        return self._params

    def history(self) -> list[tuple[float, float, float]]:
        """Recent ``(sim_time [s], step_ms, energy_total [J] or nan)`` samples, one per
        published frame, oldest first (:class:`~softbody_server.runtime.frames.History`)."""
        return self._history.samples()

    @property
    def topology(self) -> Topology | None:
        return self._topology

    # ----------------------------------------------------------------------------- lifecycle
    def start(self) -> SimulationLoop:
        if self._thread is not None:
            raise RuntimeError("SimulationLoop already started")
        if self.gil_switch_s is not None and sys.getswitchinterval() > self.gil_switch_s:
            sys.setswitchinterval(self.gil_switch_s)
        self._thread = threading.Thread(target=self._run, name="softbody-sim", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout)

    def __enter__(self) -> SimulationLoop:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _wake(self) -> None:
        self._wake_event.set()

    def _unsubscribe(self, sub: Subscription) -> None:
        with self._subs_lock:
            if sub in self._subs:
                self._subs.remove(sub)

    # ----------------------------------------------------------------------- simulation thread
    def _run(self) -> None:
        now = time.perf_counter()
        self._win_start = self._last_log = now
        budget = self.budget
        budget.start(now)
        self._renice([threading.get_native_id(), *budget.worker_tids])
        deadline = now + self.period
        since_publish = 0
        while not self._stop.is_set():
            t0 = time.perf_counter()
            had_commands = self._drain_commands()
            budget.mark("commands")
            if time.perf_counter() - t0 > 2 * self.period:
                # A long command (a reload, a neighbourhood rebuild): restart the schedule.
                self._stalls += 1
                deadline = time.perf_counter() + self.period
                budget.rebase()
            sim = self.simulator
            if had_commands:
                self._end_rest()
            self._check_topology(sim)

            if sim.paused:
                # Nothing to step: publish what changed, then wait for a command.
                if self._dirty:
                    self._publish(sim)
                self._deliver()
                self._update_stats(time.perf_counter())
                self._wake_event.wait(0.1)
                self._wake_event.clear()
                deadline = time.perf_counter() + self.period
                budget.mark("sleep")
                budget.rebase()
                continue

            workers = budget.worker_mark()
            self._step(sim)
            budget.mark("step", workers)
            since_publish += 1
            # Behind schedule, a frame waits (up to one more stream period) for a step that
            # is on time: catch-up steps then cost only their step.
            behind = time.perf_counter() > deadline and since_publish < 2 * self.publish_every
            if since_publish >= self.publish_every and not behind:
                since_publish = 0
                self._check_rest(sim)
                if not self.at_rest or self._dirty:
                    self._publish(sim)
                budget.mark("publish")

            now = time.perf_counter()
            budget.end_slot(now - deadline)
            if now > deadline:
                self._missed += 1
                if now - deadline > self.max_lag * self.period:
                    lost = int((now - deadline) / self.period)
                    self._skipped += lost
                    deadline += lost * self.period
            self._update_stats(now)
            self._deliver()  # last: a woken viewer thread takes the GIL while this one sleeps
            budget.mark("other")
            asleep = self._sleep_until(deadline)
            budget.mark("sleep", asleep=asleep)
            deadline += self.period
        self._update_stats(time.perf_counter(), force=True)

    def _renice(self, tids: list[int]) -> None:
        if self.nice is None or self.nice_refused is not None:
            return
        self.nice_refused = set_nice(tids, self.nice)
        if self.nice_refused is not None:
            log.warning("physics priority not raised: %s", self.nice_refused)

    def _check_topology(self, sim) -> None:
        """A new :class:`Topology` when the simulator's changed (a cut, a neighbourhood change, a
        reload); a version bump that kept the model (a Reset without cuts) keeps it."""
        version = self._version()
        if self._topology is not None and self._topology_seen == version:
            return
        self._topology_seen = version
        if self._topology is None or self._topology_model is not sim.model:
            self._topology = topology_of(sim, version)
            self._topology_model = sim.model
            self._dirty = True

    def _version(self) -> int:
        return self._version_base + int(self.simulator.topology_version)

    def _sleep_until(self, deadline: float) -> float:
        """Sleep, then spin, until ``deadline``; returns the time it meant to sleep [s]."""
        remaining = deadline - time.perf_counter() - self.spin_s
        if remaining > 0:
            # A command wakes us early only to be queued; it is applied at the deadline anyway.
            time.sleep(remaining)
        while time.perf_counter() < deadline:
            pass
        return max(remaining, 0.0)

    def _drain_commands(self) -> bool:
        ran = False
        while True:
            try:
                fn, future = self._commands.get_nowait()
            except queue.Empty:
                return ran
            ran = True
            if not future.set_running_or_notify_cancel():
                continue
            error: BaseException | None = None
            try:
                result = fn(self.simulator)
            except UserError as exc:
                log.info("command rejected: %s", exc)
                error = exc
            except Exception as exc:  # a bug in a command must not kill the loop
                self._errors += 1
                log.exception("command failed")
                error = exc
            self._dirty = True
            # The snapshot first: a future's callbacks see the parameters the command left.
            self._params = MappingProxyType(params_of(self.simulator))
            if error is not None:
                future.set_exception(error)
            else:
                future.set_result(result)

    def _step(self, sim) -> None:
        t0 = time.perf_counter()
        try:
            st = sim.step()
            self.last_substeps = int(getattr(st, "substeps", 0) or self.last_substeps)
        except Exception:
            # The watchdog should have caught it; pause rather than die.
            self._errors += 1
            log.exception("simulator step failed; pausing")
            sim.paused = True
        self._win_step_ms.append(1e3 * (time.perf_counter() - t0))
        self._steps += 1
        self._win_steps += 1
        self._win_sim_time += float(sim.params.dt)

    def _publish(self, sim) -> None:
        with self._subs_lock:
            subs = [s for s in self._subs if not s.closed]
        self._dirty = False
        wanted: set[str] = set()
        for s in subs:
            wanted |= s.outputs
        energy: Lazy | None = None
        t0 = time.perf_counter()
        fields: dict[str, Any] = {}
        if "positions" in wanted:
            fields["positions"] = _frozen(sim.positions, np.float32)
        if wanted & _LATER:  # taken now, evaluated by the first viewer thread that reads it
            snap = sim.output_snapshot(energy="energy" in wanted)
            for name in ("particle_stress", "spring_stress"):
                if name in wanted:
                    fields[name] = _lazy_float32(getattr(snap, name))
            if "energy" in wanted:
                energy = Lazy(lambda: {k: float(v) for k, v in snap.energy().items()})
                fields["energy"] = energy
        if "mesh" in wanted:
            fields["mesh"] = LazyMesh.of(sim)
        if self._topology is not None and len(self._topology.obstacle_owner):
            fields["obstacle_offsets"] = obstacle_offsets(sim)
        if wanted:
            self._win_frame_ms.append(1e3 * (time.perf_counter() - t0))
        step_ms = self._win_step_ms[-1] if self._win_step_ms else float("nan")
        self._history.add(float(sim.time), step_ms, energy)
        if not wanted and not any(s._callback for s in subs):
            return  # nobody needs anything: no frame (and no stream rate)
        self._frame_index += 1
        frame = Frame(
            index=self._frame_index,
            sim_time=float(sim.time),
            wall_time=time.perf_counter(),
            topology=self._topology,
            stats=self.stats,
            params=self._params,
            **fields,
        )
        self._published += 1
        self._win_published += 1
        self._pending = (frame, subs)

    def _deliver(self) -> None:
        """Hand the frame :meth:`_publish` made to its subscribers (at the end of the slot)."""
        if self._pending is not None:
            frame, subs = self._pending
            self._pending = None
            for s in subs:
                s._deliver(frame)
