"""The simulation thread: fixed-rate stepping, a command queue, and published frames.

:class:`SimulationLoop` owns the :class:`~softbody_server.physics.Simulator` (which is
single-threaded) and is the only thread that ever calls it. Viewers (the viser app, the native
client endpoint) never touch the simulator: they

- **submit commands** (:meth:`SimulationLoop.submit` or the typed helpers such as
  :meth:`SimulationLoop.set_params`); each is a callable ``fn(simulator)`` applied between two
  steps, in submission order, and returns a :class:`concurrent.futures.Future`. A command that
  raises :class:`~softbody_server.errors.UserError` fails only its own future (the submitting
  viewer shows the message); the loop carries on.
- **subscribe to frames** (:meth:`SimulationLoop.subscribe`): each subscription names the outputs
  it needs (:data:`OUTPUTS`); the loop computes only the union of what the open subscriptions ask
  for, at the stream rate, and hands every subscription the newest immutable :class:`Frame`
  (older unread frames are dropped, so a slow viewer never queues work or slows the loop).

Timing: step ``k`` is due at ``t0 + k / rate`` (wall clock, ``time.perf_counter``). The loop sleeps
until the deadline (``time.sleep`` to just before it, then a short spin), counts a *missed
deadline* when a step finishes after its due time, catches up late steps one at a time, and skips
ahead (drops the lost steps, counted in ``skipped_steps``) when it is more than ``max_lag`` periods
behind, instead of bursting. Commands that take long (a model reload) reset the schedule and are
counted as ``stalls``, not as missed deadlines.

This module must not import viser: it is shared by every endpoint.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import queue
import sys
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import Future
from typing import Any

import numpy as np

from softbody_server.errors import UserError

log = logging.getLogger("softbody.server")

OUTPUTS = frozenset({"positions", "particle_stress", "spring_stress", "mesh", "energy"})
"""Outputs a subscription may ask for.

- ``positions``: particle positions ``(P, 3) float32`` [m] and ``alive (P,) bool``.
- ``particle_stress``: ``(P,) float32``, 0 at rest, ~1 "very red".
- ``spring_stress``: ``(S,) float32``, same scale.
- ``mesh``: deformed mesh ``vertices (V, 3) float32`` [m] and ``normals (V, 3) float32``.
- ``energy``: ``dict(kinetic, spring, gravity, total)`` [J].
"""


def _frozen(array: np.ndarray | None, dtype: Any = None) -> np.ndarray | None:
    """A private, read-only copy of ``array`` (so published frames are immutable)."""
    if array is None:
        return None
    out = np.array(array, dtype=dtype, copy=True)
    out.flags.writeable = False
    return out


@dataclasses.dataclass(frozen=True)
class Topology:
    """What changes only on a cut, a neighbourhood change or a reload (``version``).

    Attributes:
        version: the simulator's ``topology_version`` when this was taken (reloads add an offset
            so the number never repeats within one loop).
        springs: ``(S, 2) int32`` particle index pairs.
        cells: ``(C, 8) int32`` corner particle indices (corner ``c = dx + 2*dy + 4*dz``).
        faces: ``(F', 3) int32`` visible mesh faces.
        alive: ``(P,) bool`` particles not removed by a cut.
        rest_vertices: ``(V, 3) float32`` undeformed mesh vertices [m] (texture coordinates).
        cell_size: lattice spacing [m].
        particle_count, spring_count, vertex_count: sizes (alive particles, springs, vertices).
    """

    version: int
    springs: np.ndarray
    cells: np.ndarray
    faces: np.ndarray
    alive: np.ndarray
    rest_vertices: np.ndarray
    cell_size: float
    particle_count: int
    spring_count: int
    vertex_count: int


@dataclasses.dataclass(frozen=True)
class LoopStats:
    """A snapshot of the loop's counters, refreshed about twice a second.

    Rates are measured over the last refresh window; counts are totals since the loop started.
    """

    particles: int = 0
    springs: int = 0
    vertices: int = 0
    step_ms: float = 0.0
    """Median wall time of one ``Simulator.step`` in the window [ms]."""
    step_ms_max: float = 0.0
    physics_hz: float = 0.0
    """Achieved steps per wall second [Hz]."""
    target_hz: float = 100.0
    missed_deadlines: int = 0
    missed_fraction: float = 0.0
    """``missed_deadlines / steps`` since start."""
    missed_recent: float = 0.0
    """Fraction of the steps in the last window that missed their deadline."""
    skipped_steps: int = 0
    stalls: int = 0
    steps: int = 0
    stream_fps: float = 0.0
    """Frames published per wall second [Hz] (0 at rest: nothing is sent)."""
    frame_ms: float = 0.0
    """Median time to compute and snapshot one frame's outputs [ms]."""
    real_time_factor: float = 0.0
    """Simulated seconds per wall second."""
    watchdog_events: int = 0
    sim_time: float = 0.0
    at_rest: bool = False
    paused: bool = False
    subscribers: int = 0

    def summary(self) -> str:
        """One log line."""
        return (
            f"particles={self.particles} springs={self.springs} vertices={self.vertices} "
            f"step={self.step_ms:.2f}ms (max {self.step_ms_max:.2f}) "
            f"physics={self.physics_hz:.1f}/{self.target_hz:.0f}Hz "
            f"missed={self.missed_deadlines} ({100 * self.missed_fraction:.2f}%) "
            f"skipped={self.skipped_steps} stream={self.stream_fps:.1f}fps "
            f"rtf={self.real_time_factor:.2f} watchdog={self.watchdog_events}"
            f"{' at-rest' if self.at_rest else ''}{' paused' if self.paused else ''}"
        )


@dataclasses.dataclass(frozen=True)
class Frame:
    """One immutable snapshot for viewers; outputs nobody asked for are ``None``.

    Attributes:
        index: publish counter (strictly increasing).
        sim_time: simulated time [s].
        wall_time: ``time.perf_counter()`` when published [s].
        topology: the current :class:`Topology` (compare ``topology.version`` to resend it).
        positions: ``(P, 3) float32`` particle positions [m] (dead particles included).
        particle_stress: ``(P,) float32``.
        spring_stress: ``(S,) float32``.
        mesh_vertices / mesh_normals: ``(V, 3) float32`` (properties: embedded on first access,
            see :class:`LazyMesh`).
        energy: ``dict(kinetic, spring, gravity, total)`` [J].
        stats: the loop's latest :class:`LoopStats`.
    """

    index: int
    sim_time: float
    wall_time: float
    topology: Topology
    stats: LoopStats
    positions: np.ndarray | None = None
    particle_stress: np.ndarray | None = None
    spring_stress: np.ndarray | None = None
    energy: dict | None = None
    mesh: LazyMesh | None = None
    """Where ``mesh_vertices`` / ``mesh_normals`` come from (computed on first access)."""

    @property
    def mesh_vertices(self) -> np.ndarray | None:
        return None if self.mesh is None else self.mesh.get()[0]

    @property
    def mesh_normals(self) -> np.ndarray | None:
        return None if self.mesh is None else self.mesh.get()[1]


class LazyMesh:
    """A frame's deformed mesh, embedded on first access by whichever viewer thread asks.

    Embedding 30k vertices takes ~1.5 ms; done here, from a private snapshot of the particle
    positions and the model's (static) embeddings, it costs the simulation thread only that
    snapshot. The kernels are serial and GIL-free, so a viewer thread may run them.
    """

    def __init__(self, vertices=None, normals=None, *, positions=None, parts=(), count=0):
        self._lock = threading.Lock()
        self._positions = positions
        self._parts = parts
        self._count = count
        self._result = None
        if vertices is not None:
            self._result = (_frozen(vertices, np.float32), _frozen(normals, np.float32))

    @classmethod
    def of(cls, simulator) -> LazyMesh:
        """Snapshot ``simulator``'s mesh: lazily when its parts expose their embeddings, else
        eagerly through ``simulator.mesh_vertices()``."""
        parts = _embedded_parts(simulator)
        if parts is None:
            return cls(*simulator.mesh_vertices())
        positions = np.array(simulator.positions, dtype=np.float64, order="C")
        return cls(positions=positions, parts=parts, count=len(simulator.rest_vertices))

    def get(self) -> tuple[np.ndarray, np.ndarray]:
        """``(vertices (V, 3) float32, normals (V, 3) float32)``, read-only."""
        with self._lock:
            if self._result is None:
                from softbody_server.geometry.embedding import embed

                vertices = np.zeros((self._count, 3), np.float32)
                normals = np.zeros((self._count, 3), np.float32)
                for embedding, p0, p1, v0, v1 in self._parts:
                    embed(embedding, self._positions[p0:p1], vertices[v0:v1], normals[v0:v1])
                vertices.flags.writeable = False
                normals.flags.writeable = False
                self._result = (vertices, normals)
                self._positions = None
            return self._result


def _embedded_parts(simulator) -> list | None:
    """``[(embedding, particle_start, particle_end, vertex_start, vertex_end)]`` of the parts
    with a mesh, when the simulator's model describes them (else ``None``: use its API)."""
    model = getattr(simulator, "model", None)
    parts = getattr(model, "parts", None)
    rest = getattr(simulator, "rest_vertices", None)
    if parts is None or rest is None:
        return None
    out = []
    try:
        for part in parts:
            if part.embedding is None:
                continue
            p0, v0 = int(part.particle_start), int(part.vertex_start)
            out.append(
                (part.embedding, p0, p0 + int(part.particle_count), v0, v0 + int(part.vertex_count))
            )
    except AttributeError:
        return None
    if sum(v1 - v0 for *_, v0, v1 in out) != len(rest):
        return None
    return out


class Subscription:
    """A viewer's mailbox: the newest frame, and which outputs this viewer needs.

    ``callback(frame)`` (optional) runs **on the simulation thread** right after publishing: it
    must only hand the frame over (e.g. ``event_loop.call_soon_threadsafe``), never block.
    Otherwise poll :meth:`wait` from the viewer's own thread.
    """

    def __init__(
        self,
        loop: SimulationLoop,
        outputs: Iterable[str],
        callback: Callable[[Frame], None] | None = None,
    ):
        self._loop = loop
        self._cond = threading.Condition()
        self._frame: Frame | None = None
        self._taken = -1
        self._callback = callback
        self.closed = False
        self.outputs = outputs  # validated by the setter

    @property
    def outputs(self) -> frozenset[str]:
        return self._outputs

    @outputs.setter
    def outputs(self, names: Iterable[str]) -> None:
        names = frozenset(names)
        unknown = names - OUTPUTS
        if unknown:
            raise UserError(
                f"unknown frame output(s) {sorted(unknown)} (known: {', '.join(sorted(OUTPUTS))})"
            )
        self._outputs = names
        self._loop._dirty = True
        self._loop._wake()  # a viewer that now needs more gets a fresh frame soon

    def _deliver(self, frame: Frame) -> None:
        with self._cond:
            self._frame = frame
            self._cond.notify_all()
        if self._callback is not None:
            try:
                self._callback(frame)
            except Exception:  # a viewer's bug must not stop the physics
                log.exception("frame callback failed")

    def latest(self) -> Frame | None:
        """The newest frame (possibly one already returned)."""
        return self._frame

    def wait(self, timeout: float | None = None) -> Frame | None:
        """Block until a frame newer than the last one returned arrives; ``None`` on timeout."""
        with self._cond:

            def ready() -> bool:
                return self.closed or (self._frame is not None and self._frame.index > self._taken)

            ok = self._cond.wait_for(ready, timeout)
            if not ok or self.closed or self._frame is None:
                return None
            self._taken = self._frame.index
            return self._frame

    def close(self) -> None:
        """Stop receiving frames (idempotent)."""
        self.closed = True
        self._loop._unsubscribe(self)
        with self._cond:
            self._cond.notify_all()


def _max_speed(sim) -> float:
    """The fastest particle's speed [m/s], in plain numpy when the velocities are exposed: a
    reduction over a few thousand particles is microseconds serially, while a parallel kernel
    launch can wait milliseconds for busy worker threads."""
    v = getattr(sim, "velocities", None)
    if v is None:
        return float(sim.max_speed())
    v = np.asarray(v)
    if v.size == 0:
        return 0.0
    axis = 1 if v.shape[-1] == 3 else 0  # (P, 3) or the kernels' (3, P)
    return float(np.sqrt(np.einsum("ij,ij->" + "ij"[1 - axis], v, v).max()))


def topology_of(simulator, version: int) -> Topology:
    """Snapshot the simulator's topology (springs, cells, visible faces, rest mesh)."""
    model = simulator.model
    alive = np.asarray(simulator.alive, dtype=bool)
    springs = np.asarray(model.springs, dtype=np.int32).reshape(-1, 2)
    cells = np.asarray(model.cells, dtype=np.int32).reshape(-1, 8)
    if hasattr(model, "cell_alive"):
        cells = cells[np.asarray(model.cell_alive, dtype=bool)]
    faces = np.asarray(simulator.visible_faces(), dtype=np.int32).reshape(-1, 3)
    rest = getattr(simulator, "rest_vertices", None)
    if rest is None:
        body = getattr(simulator, "body", None)
        rest = body.mesh.vertices if body is not None else simulator.mesh_vertices()[0]
    cell_size = float(getattr(model, "cell_size", 0.0) or 0.0)
    return Topology(
        version=version,
        springs=_frozen(springs),
        cells=_frozen(cells),
        faces=_frozen(faces),
        alive=_frozen(alive),
        rest_vertices=_frozen(rest, np.float32),
        cell_size=cell_size,
        particle_count=int(alive.sum()),
        spring_count=len(springs),
        vertex_count=len(rest),
    )


class SimulationLoop:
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
    ):
        if not (rate > 0 and np.isfinite(rate)):
            raise UserError(f"physics rate must be a positive number of Hz, got {rate}")
        if not (stream_hz > 0 and np.isfinite(stream_hz)):
            raise UserError(f"stream rate must be a positive number of Hz, got {stream_hz}")
        self.simulator = simulator
        self.rate = float(rate)
        self.period = 1.0 / self.rate
        self.publish_every = max(1, round(self.rate / min(stream_hz, self.rate)))
        self.rest_speed = float(rest_speed)
        self.rest_seconds = float(rest_seconds)
        self.max_lag = int(max_lag)
        self.spin_s = float(spin_s)
        self.log_every = float(log_every)
        self.gil_switch_s = gil_switch_s

        self._commands: queue.SimpleQueue = queue.SimpleQueue()
        self._wake_event = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._subs: list[Subscription] = []
        self._subs_lock = threading.Lock()
        self._frame_index = 0
        self._version_base = 0
        self._topology: Topology | None = None
        self._dirty = True  # publish a frame at the next opportunity even if at rest
        self._rest_since: float | None = None
        self.at_rest = False
        self.stats = LoopStats(target_hz=self.rate)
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
        self._history: collections.deque = collections.deque(maxlen=600)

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

    def set_params(self, **changes) -> Future:
        """``simulator.set_params(**changes)`` on the simulation thread."""
        return self.submit(lambda sim: sim.set_params(**changes))

    def set_local_force(self, indices, force) -> Future:
        """Force [N per particle] on ``indices``, replacing the previous local force."""
        indices = np.asarray(indices, dtype=np.int64).copy()
        force = np.asarray(force, dtype=np.float64).copy()
        return self.submit(lambda sim: sim.set_local_force(indices, force))

    def clear_local_force(self) -> Future:
        return self.submit(lambda sim: sim.clear_local_force())

    def set_global_force(self, force) -> Future:
        force = np.asarray(force, dtype=np.float64).copy()
        return self.submit(lambda sim: sim.set_global_force(force))

    def cut(self, indices) -> Future:
        """Remove the particles ``indices`` (and their springs/cells); result: how many went."""
        indices = np.asarray(indices, dtype=np.int64).copy()
        return self.submit(lambda sim: sim.cut(indices))

    def set_paused(self, paused: bool) -> Future:
        def fn(sim):
            sim.paused = bool(paused)

        return self.submit(fn)

    def step_once(self) -> Future:
        """Advance exactly one step, also (and mainly) while paused; stays paused."""

        def fn(sim):
            was_paused = sim.paused
            sim.paused = False
            try:
                return sim.step()
            finally:
                sim.paused = was_paused or sim.paused  # the watchdog may have paused it

        return self.submit(fn)

    def reset(self) -> Future:
        return self.submit(lambda sim: sim.reset())

    def replace_simulator(self, build: Callable[[], Any]) -> Future:
        """Build a new simulator **on the simulation thread** (the build may use parallel kernels)
        and swap it in; if ``build`` raises, the current body stays. Result: the new simulator."""

        def fn(_old):
            new = build()
            self.simulator = new
            self._version_base += 1_000_000
            self._topology = None
            return new

        return self.submit(fn)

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

    def history(self) -> list[tuple[float, float, float]]:
        """Recent ``(sim_time [s], step_ms, energy_total [J] or nan)`` samples, oldest first."""
        return list(self._history)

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
        deadline = now + self.period
        since_publish = 0
        while not self._stop.is_set():
            t0 = time.perf_counter()
            had_commands = self._drain_commands()
            if time.perf_counter() - t0 > 2 * self.period:
                # A long command (a reload, a neighbourhood rebuild): restart the schedule.
                self._stalls += 1
                deadline = time.perf_counter() + self.period
            sim = self.simulator
            if had_commands:
                self._end_rest()
            if self._topology is None or self._topology.version != self._version():
                self._topology = topology_of(sim, self._version())
                self._dirty = True

            if sim.paused:
                # Nothing to step: publish what changed, then wait for a command.
                if self._dirty:
                    self._publish(sim)
                self._update_stats(time.perf_counter())
                self._wake_event.wait(0.1)
                self._wake_event.clear()
                deadline = time.perf_counter() + self.period
                continue

            self._step(sim)
            since_publish += 1
            if since_publish >= self.publish_every:
                since_publish = 0
                self._check_rest(sim)
                if not self.at_rest or self._dirty:
                    self._publish(sim)

            now = time.perf_counter()
            if now > deadline:
                self._missed += 1
                if now - deadline > self.max_lag * self.period:
                    lost = int((now - deadline) / self.period)
                    self._skipped += lost
                    deadline += lost * self.period
            self._update_stats(now)
            self._sleep_until(deadline)
            deadline += self.period
        self._update_stats(time.perf_counter(), force=True)

    def _version(self) -> int:
        return self._version_base + int(self.simulator.topology_version)

    def _sleep_until(self, deadline: float) -> None:
        remaining = deadline - time.perf_counter() - self.spin_s
        if remaining > 0:
            # A command wakes us early only to be queued; it is applied at the deadline anyway.
            time.sleep(remaining)
        while time.perf_counter() < deadline:
            pass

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
            try:
                result = fn(self.simulator)
            except UserError as exc:
                log.info("command rejected: %s", exc)
                future.set_exception(exc)
            except Exception as exc:  # a bug in a command must not kill the loop
                self._errors += 1
                log.exception("command failed")
                future.set_exception(exc)
            else:
                future.set_result(result)
            self._dirty = True

    def _step(self, sim) -> None:
        t0 = time.perf_counter()
        try:
            sim.step()
        except Exception:
            # The watchdog should have caught it; pause rather than die.
            self._errors += 1
            log.exception("simulator step failed; pausing")
            sim.paused = True
        self._win_step_ms.append(1e3 * (time.perf_counter() - t0))
        self._steps += 1
        self._win_steps += 1
        self._win_sim_time += float(sim.params.dt)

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

    def _publish(self, sim) -> None:
        with self._subs_lock:
            subs = [s for s in self._subs if not s.closed]
        self._dirty = False
        wanted: set[str] = set()
        for s in subs:
            wanted |= s.outputs
        energy = None
        t0 = time.perf_counter()
        fields: dict[str, Any] = {}
        if "positions" in wanted:
            fields["positions"] = _frozen(sim.positions, np.float32)
        if "particle_stress" in wanted:
            fields["particle_stress"] = _frozen(sim.particle_stress(), np.float32)
        if "spring_stress" in wanted:
            fields["spring_stress"] = _frozen(sim.spring_stress(), np.float32)
        if "mesh" in wanted:
            fields["mesh"] = LazyMesh.of(sim)
        if "energy" in wanted:
            energy = {k: float(v) for k, v in sim.energy().items()}
            fields["energy"] = energy
        if wanted:
            self._win_frame_ms.append(1e3 * (time.perf_counter() - t0))
        step_ms = self._win_step_ms[-1] if self._win_step_ms else float("nan")
        self._history.append(
            (float(sim.time), step_ms, energy["total"] if energy else float("nan"))
        )
        if not wanted and not any(s._callback for s in subs):
            return  # nobody needs anything: no frame (and no stream rate)
        self._frame_index += 1
        frame = Frame(
            index=self._frame_index,
            sim_time=float(sim.time),
            wall_time=time.perf_counter(),
            topology=self._topology,
            stats=self.stats,
            **fields,
        )
        self._published += 1
        self._win_published += 1
        for s in subs:
            s._deliver(frame)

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
            skipped_steps=self._skipped,
            stalls=self._stalls,
            steps=self._steps,
            stream_fps=self._win_published / span,
            frame_ms=float(np.median(self._win_frame_ms)) if self._win_frame_ms else 0.0,
            real_time_factor=self._win_sim_time / span,
            watchdog_events=len(getattr(sim, "events", ())),
            sim_time=float(sim.time),
            at_rest=self.at_rest,
            paused=bool(sim.paused),
            subscribers=n_subs,
        )
        self._win_start = now
        self._win_missed0 = self._missed
        self._win_steps = self._win_published = 0
        self._win_sim_time = 0.0
        self._win_step_ms = []
        self._win_frame_ms = []
        if self.log_every > 0 and now - self._last_log >= self.log_every:
            self._last_log = now
            log.info("%s", self.stats.summary())
