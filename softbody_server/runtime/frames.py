"""What the simulation thread publishes: immutable :class:`Frame` snapshots and their parts.

A :class:`Frame` holds the outputs its subscribers asked for (:data:`OUTPUTS`), the current
:class:`Topology` (resent by viewers when its ``version`` changes), the loop's :class:`LoopStats`
(rates, watchdog events) and the live parameters. Viewers read the simulation only through
frames and command results.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from softbody_server.runtime.attachment import Attachment, of_parts
from softbody_server.runtime.contract import Simulated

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


_EMPTY3F = _frozen(np.zeros((0, 3), np.float32))
_EMPTY3I = _frozen(np.zeros((0, 3), np.int32))
_EMPTY1I = _frozen(np.zeros(0, np.int32))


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
        rest_positions: ``(P, 3) float32`` undeformed particle positions [m] (what a viewer
            needs once per topology: the native protocol's ``Topology.rest_positions``).
        cell_size: lattice spacing [m].
        particle_count, spring_count, vertex_count: sizes (alive particles, springs, vertices).
        body_particles: alive particles of each body, in ``[[bodies]]`` order (particles are
            numbered body by body).
        obstacle_vertices / obstacle_faces / obstacle_owner: the obstacles' surfaces at t = 0
            (``(N, 3) float32`` [m], ``(M, 3) int32``, ``(N,) int32`` the obstacle of each
            vertex; empty without ``[[obstacles]]``); a frame's ``obstacle_offsets`` moves them.
        attachment: how the mesh follows the particles
            (:class:`~softbody_server.runtime.attachment.Attachment`; ``None`` without a mesh):
            what a viewer that embeds the mesh itself needs (native protocol 2, the browser's
            skinned mesh).
    """

    version: int
    springs: np.ndarray
    cells: np.ndarray
    faces: np.ndarray
    alive: np.ndarray
    rest_vertices: np.ndarray
    rest_positions: np.ndarray
    cell_size: float
    particle_count: int
    spring_count: int
    vertex_count: int
    body_particles: tuple[int, ...] = ()
    obstacle_vertices: np.ndarray = dataclasses.field(default_factory=lambda: _EMPTY3F)
    obstacle_faces: np.ndarray = dataclasses.field(default_factory=lambda: _EMPTY3I)
    obstacle_owner: np.ndarray = dataclasses.field(default_factory=lambda: _EMPTY1I)
    attachment: Attachment | None = None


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
    missed_unexplained: int = 0
    """Missed deadlines the simulation thread's CPU wait does not explain (the server's own;
    :mod:`~softbody_server.runtime.budget`)."""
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
    events: tuple[str, ...] = ()
    """The simulator's watchdog events since its last reset or reload (messages, oldest first;
    how a viewer learns of them)."""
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
            f"missed={self.missed_deadlines} ({100 * self.missed_fraction:.2f}%, "
            f"{self.missed_unexplained} not CPU wait) "
            f"skipped={self.skipped_steps} stream={self.stream_fps:.1f}fps "
            f"rtf={self.real_time_factor:.2f} watchdog={self.watchdog_events}"
            f"{' at-rest' if self.at_rest else ''}{' paused' if self.paused else ''}"
        )


class Lazy:
    """A value computed on first access (:meth:`get`) by whichever thread asks first, once
    (thread-safe); the simulation thread only makes it (a frame's energy and stresses:
    :meth:`~softbody_server.physics.outputs.Outputs.output_snapshot`)."""

    def __init__(self, compute: Callable[[], Any]):
        self._lock = threading.Lock()
        self._compute: Callable[[], Any] | None = compute
        self._value: Any = None

    @property
    def done(self) -> bool:
        return self._compute is None

    def get(self) -> Any:
        with self._lock:
            if self._compute is not None:
                self._value = self._compute()
                self._compute = None  # frees the snapshot it read
            return self._value


class _Resolved:
    """A :class:`Frame` field that may be given a :class:`Lazy`: reading it gives the value."""

    def __set_name__(self, owner, name: str) -> None:
        self._name = "_" + name

    def __get__(self, frame, owner=None):
        if frame is None:
            return None  # the field's default
        value = frame.__dict__[self._name]
        return value.get() if isinstance(value, Lazy) else value

    def __set__(self, frame, value) -> None:
        frame.__dict__[self._name] = value


#: [Hz] energies per wall second that :class:`History` keeps for the viewers' plot (issue 15:
#: an energy costs ~0.9 ms at bunny resolution 40; a frame's own energy, read from the frame,
#: is there for every frame)
ENERGY_PLOT_HZ = 10.0


class History:
    """The loop's recent ``(sim_time [s], step_ms, energy)`` samples, one per published frame
    (the stats plot: :meth:`~softbody_server.runtime.loop.SimulationLoop.history`).

    One sample in ``plot_every`` keeps its frame's energy (a :class:`Lazy`: about
    :data:`ENERGY_PLOT_HZ` a second, the plot's rate); the others' is nan. :meth:`samples`
    evaluates, on the caller's thread, the kept energies no viewer read; one still unread
    ``pending`` samples later is dropped (nan), so the snapshots held stay few. Only the
    simulation thread calls :meth:`add`."""

    def __init__(self, plot_every: int, size: int = 600, pending: int = 100):
        self.plot_every = int(plot_every)
        self.pending = int(pending)
        self._rows: collections.deque = collections.deque(maxlen=size)
        self._n = 0

    def add(self, sim_time: float, step_ms: float, energy: Lazy | None) -> None:
        kept = energy if self._n % self.plot_every == 0 else None
        self._n += 1
        rows = self._rows
        rows.append((sim_time, step_ms, kept))
        if len(rows) >= self.pending:  # nobody reads it: let its snapshot go
            old = rows[-self.pending]
            if old[2] is not None and not old[2].done:
                rows[-self.pending] = (*old[:2], None)

    def samples(self) -> list[tuple[float, float, float]]:
        nan = float("nan")
        return [(t, ms, nan if e is None else e.get()["total"]) for t, ms, e in list(self._rows)]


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
            ``particle_stress``, ``spring_stress`` and ``energy`` may be given as a
            :class:`Lazy`: computed on first access, by the thread that reads them.
        obstacle_offsets: ``(K, 3) float32`` [m] each obstacle's displacement from its pose in
            the topology (None without obstacles).
        stats: the loop's latest :class:`LoopStats`.
        params: the live parameters (:func:`~softbody_server.runtime.contract.params_of`) as of
            this frame, read-only.
    """

    index: int
    sim_time: float
    wall_time: float
    topology: Topology
    stats: LoopStats
    params: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    positions: np.ndarray | None = None
    particle_stress: np.ndarray | None = _Resolved()
    spring_stress: np.ndarray | None = _Resolved()
    energy: dict | None = _Resolved()
    obstacle_offsets: np.ndarray | None = None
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
    def of(cls, simulator: Simulated) -> LazyMesh:
        """Snapshot ``simulator``'s mesh: its particle positions and its parts' embeddings."""
        parts = embedded_parts(simulator)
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


def embedded_parts(simulator: Simulated) -> list[tuple]:
    """``[(embedding, particle_start, particle_end, vertex_start, vertex_end)]`` of the parts
    with a mesh (``simulator.skin``); together they cover every vertex of ``rest_vertices``."""
    out = []
    for part in simulator.skin.parts:
        p0, v0 = int(part.particle_start), int(part.vertex_start)
        out.append(
            (part.embedding, p0, p0 + int(part.particle_count), v0, v0 + int(part.vertex_count))
        )
    return out


def topology_of(simulator: Simulated, version: int) -> Topology:
    """Snapshot the simulator's topology (springs, cells, visible faces, rest shapes)."""
    model = simulator.model
    alive = np.asarray(simulator.alive, dtype=bool)
    springs = np.asarray(model.springs, dtype=np.int32).reshape(-1, 2)
    cells = np.asarray(model.cells, dtype=np.int32).reshape(-1, 8)
    cells = cells[np.asarray(model.cell_alive, dtype=bool)]
    faces = np.asarray(simulator.visible_faces(), dtype=np.int32).reshape(-1, 3)
    rest = simulator.rest_vertices
    rest_positions = np.asarray(model.rest_positions, dtype=np.float32).reshape(-1, 3)
    cell_size = float(model.cell_size or 0.0)
    bodies = tuple(
        int(alive[p.particle_start : p.particle_start + p.particle_count].sum())
        for p in model.parts
    )
    extra = {}
    if model.obstacles is not None:
        v, f, owner = model.obstacles.surface()
        extra = {"obstacle_vertices": v, "obstacle_faces": f, "obstacle_owner": owner}
    parts = embedded_parts(simulator)
    return Topology(
        version=version,
        springs=_frozen(springs),
        cells=_frozen(cells),
        faces=_frozen(faces),
        alive=_frozen(alive),
        rest_vertices=_frozen(rest, np.float32),
        rest_positions=_frozen(rest_positions, np.float32),
        cell_size=cell_size,
        particle_count=int(alive.sum()),
        spring_count=len(springs),
        vertex_count=len(rest),
        body_particles=bodies,
        **extra,
        attachment=of_parts(parts, len(rest)) if parts else None,
    )


def obstacle_offsets(simulator: Simulated) -> np.ndarray | None:
    """``(K, 3) float32`` the obstacles' displacements at the simulator's time (None without
    obstacles): read-only, a frame's ``obstacle_offsets``."""
    obstacles = simulator.model.obstacles
    if obstacles is None:
        return None
    return _frozen(obstacles.offsets(simulator.time))
