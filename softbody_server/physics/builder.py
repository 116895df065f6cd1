"""ModelBuilder: bodies, pins and the floor in; one finalized :class:`Model` out.

The one way to make a model (scenes, studies, benchmarks and tests all come through here)::

    b = ModelBuilder()
    body = b.add_block((8, 8, 8), spacing=0.05, offset=(0, 0.5, 0))   # or add_lattice(...)
    b.pin(b.rest_positions[:, 1] >= 0.8)                              # (P,) bool so far
    b.set_floor(height=0.0, friction=0.5)
    model = b.finalize("float32")

Bodies are concatenated in the order added (particle, spring and cell indices are shifted);
``add_lattice`` takes anything with the fields of :class:`geometry.lattice.Lattice` that the
physics reads (``particle_pos (P, 3)`` [m], ``particle_grid (P, 3) int``, ``cells (C, 8)``,
``springs (S, 2)``, ``rest_length (S,)`` [m], ``stiffness_scale (S,)`` or None, ``neighbours``,
``cell_size`` [m]). A mesh attached to a body (``attachment``) is collected into a
:class:`~softbody_server.skin.Skin` (:meth:`ModelBuilder.skin`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from softbody_server.errors import UserError
from softbody_server.physics.model import BodyPart, Floor, Model


@dataclass
class _Body:
    name: str
    pos: np.ndarray  # (P, 3) float64 [m], world frame
    grid: np.ndarray  # (P, 3) int32
    cells: np.ndarray  # (C, 8) int32, body-local
    springs: np.ndarray  # (S, 2) int32, body-local
    rest: np.ndarray  # (S,) float64 [m]
    scale: np.ndarray  # (S,) float64
    neighbours: int
    cell_size: float
    attachment: Any = None  # geometry.embedding.Embedding
    mesh_vertices: np.ndarray | None = None  # (V, 3) float64, world frame
    mesh_faces: np.ndarray | None = None  # (F, 3) int32, body-local vertex ids
    source: Any = None


class ModelBuilder:
    """Collects bodies, pins and a floor; :meth:`finalize` makes the :class:`Model`."""

    def __init__(self) -> None:
        self._bodies: list[_Body] = []
        self._pinned: list[np.ndarray] = []
        self.floor: Floor | None = None
        self.collisions = None
        self.obstacles = None

    # -- bodies ----------------------------------------------------------------------------
    def add_lattice(
        self,
        lattice: Any,
        *,
        offset=(0.0, 0.0, 0.0),
        scale: float = 1.0,
        name: str | None = None,
        attachment: Any = None,
        mesh: Any = None,
        source: Any = None,
    ) -> int:
        """Add a lattice scaled by ``scale`` then translated by ``offset`` [m]; returns the
        body index. ``attachment`` + ``mesh`` (``vertices (V, 3)``, ``faces (F, 3)``, in the
        lattice's frame): the mesh that follows the body (the skin)."""
        pos = np.asarray(lattice.particle_pos, np.float64)
        rest = np.asarray(lattice.rest_length, np.float64)
        cell_size = float(getattr(lattice, "cell_size", 0.0) or 0.0)
        if scale != 1.0:
            pos, rest, cell_size = pos * scale, rest * scale, cell_size * scale
        off = np.asarray(offset, float)
        springs = np.asarray(lattice.springs, np.int32).reshape(-1, 2)
        sc = getattr(lattice, "stiffness_scale", None)
        body = _Body(
            name=name or f"body{len(self._bodies)}",
            pos=pos + off,
            grid=np.asarray(lattice.particle_grid, np.int32),
            cells=np.asarray(lattice.cells, np.int32).reshape(-1, 8),
            springs=springs,
            rest=rest,
            scale=np.ones(len(springs)) if sc is None else np.asarray(sc, np.float64),
            neighbours=int(lattice.neighbours),
            cell_size=cell_size,
            source=source,
        )
        if attachment is not None and mesh is not None:
            body.attachment = attachment
            body.mesh_vertices = np.asarray(mesh.vertices, np.float64) * scale + off
            body.mesh_faces = np.asarray(mesh.faces, np.int32)
        self._bodies.append(body)
        self._pinned.append(np.zeros(pos.shape[0], bool))
        return len(self._bodies) - 1

    def add_block(
        self,
        shape,
        *,
        spacing: float,
        neighbours: int = 26,
        offset=(0.0, 0.0, 0.0),
        name: str | None = None,
    ) -> int:
        """Add a full block of ``shape`` particles (``geometry.lattice.block_lattice``)."""
        from softbody_server.geometry.lattice import block_lattice

        lat = block_lattice(shape, spacing=spacing, neighbours=neighbours)
        return self.add_lattice(lat, offset=offset, name=name)

    def add_particles(
        self,
        positions,
        grid,
        springs,
        rest_length,
        *,
        neighbours: int = 6,
        cells=None,
        name: str | None = None,
    ) -> int:
        """Add particles with explicit springs (closed-form tests: any rest length); ``grid``
        ``(P, 3) int`` lattice coordinates, springs join grid neighbours."""
        lat = _Arrays(
            particle_pos=np.asarray(positions, float).reshape(-1, 3),
            particle_grid=np.asarray(grid, np.int32).reshape(-1, 3),
            cells=np.zeros((0, 8), np.int32) if cells is None else np.asarray(cells, np.int32),
            springs=np.asarray(springs, np.int32).reshape(-1, 2),
            rest_length=np.asarray(rest_length, float).reshape(-1),
            stiffness_scale=None,
            neighbours=int(neighbours),
            cell_size=1.0,
        )
        return self.add_lattice(lat, name=name)

    # -- pins, floor -----------------------------------------------------------------------
    @property
    def particle_count(self) -> int:
        return sum(b.pos.shape[0] for b in self._bodies)

    @property
    def rest_positions(self) -> np.ndarray:
        """``(P, 3) float64`` [m] rest positions of the bodies added so far (world frame)."""
        if not self._bodies:
            return np.zeros((0, 3))
        return np.concatenate([b.pos for b in self._bodies])

    def pin(self, selection) -> None:
        """Anchor particles: a ``(P,) bool`` mask over the particles added so far, or indices."""
        P = self.particle_count
        sel = np.asarray(selection)
        if sel.dtype != bool:
            idx = sel.astype(np.int64).reshape(-1)
            if idx.size and (idx.min() < 0 or idx.max() >= P):
                raise UserError(f"pin: particle index out of range 0..{P - 1}")
            sel = np.zeros(P, bool)
            sel[idx] = True
        if sel.shape != (P,):
            raise UserError(f"pin: a mask must have one entry per particle ({P})")
        start = 0
        for i, b in enumerate(self._bodies):
            n = b.pos.shape[0]
            self._pinned[i] |= sel[start : start + n]
            start += n

    def set_collisions(self, collisions) -> None:
        """Particle contacts (a :class:`~softbody_server.collision_scene.Collisions`): between
        bodies and/or within one (``self_contacts``); particles are numbered body by body, in
        the order the bodies were added."""
        self.collisions = collisions

    def set_obstacles(self, obstacles) -> None:
        """Static or moving colliders (:class:`~softbody_server.physics.obstacles.ObstacleSet`,
        from ``collision_scene.build_obstacles``; a mesh's distance grid is built there, once)."""
        self.obstacles = obstacles

    def set_floor(self, *, height: float = 0.0, friction: float = 0.5, restitution: float = 0.0):
        """A ground plane ``y = height`` [m] (Coulomb ``friction``, normal ``restitution``)."""
        self.floor = Floor(float(height), float(friction), float(restitution))

    # -- finalize --------------------------------------------------------------------------
    def finalize(self, dtype="float32", *, neighbours: int | None = None) -> Model:
        """The model (kernel tables in ``dtype``); the builder can be finalized again."""
        bodies = self._bodies
        if not bodies:
            raise UserError("a model needs at least one body")
        parts = []
        p0 = c0 = 0
        springs, cells = [], []
        for b in bodies:
            P, C = b.pos.shape[0], b.cells.shape[0]
            springs.append(b.springs + p0)
            cells.append(b.cells + p0)
            parts.append(BodyPart(name=b.name, particle_start=p0, particle_count=P, cell_start=c0,
                                  cell_count=C))  # fmt: skip
            p0 += P
            c0 += C
        model = Model(
            rest_positions=np.concatenate([b.pos for b in bodies]),
            particle_grid=np.concatenate([b.grid for b in bodies]),
            springs=np.concatenate(springs),
            rest_length=np.concatenate([b.rest for b in bodies]),
            stiffness_scale=np.concatenate([b.scale for b in bodies]),
            cells=np.concatenate(cells),
            cell_alive=np.ones(c0, bool),
            alive=np.ones(p0, bool),
            pinned=np.concatenate(self._pinned),
            neighbours=int(neighbours or max(b.neighbours for b in bodies)),
            parts=parts,
            dtype=np.dtype(dtype),
            cell_size=bodies[0].cell_size,
            floor=self.floor,
            collisions=self.collisions,
            obstacles=self.obstacles,
        )
        model.rebuild_tables()
        return model

    def skin(self):
        """The meshes attached to the bodies, as one :class:`~softbody_server.skin.Skin`."""
        from softbody_server.skin import Skin, SkinPart

        parts, p0, c0, v0 = [], 0, 0, 0
        for b in self._bodies:
            if b.attachment is not None:
                V = b.mesh_vertices.shape[0]
                parts.append(SkinPart(b.attachment, p0, b.pos.shape[0], c0, v0, V,
                                      b.mesh_vertices, b.mesh_faces + v0))  # fmt: skip
                v0 += V
            p0 += b.pos.shape[0]
            c0 += b.cells.shape[0]
        return Skin(parts)

    @property
    def sources(self) -> list:
        """What each body was built from (a geometry Body for meshes, else None)."""
        return [b.source for b in self._bodies]


def select(rest, *, above=None, below=None, box=None, indices=None) -> np.ndarray:
    """``(P,) bool``: particles whose rest ``y >= above`` or ``y <= below`` [m], inside ``box``
    ``((x0, y0, z0), (x1, y1, z1))`` [m], or listed in ``indices`` (any match selects)."""
    rest = np.asarray(rest)
    P = rest.shape[0]
    m = np.zeros(P, bool)
    if above is not None:
        m |= rest[:, 1] >= above
    if below is not None:
        m |= rest[:, 1] <= below
    if box is not None:
        lo, hi = np.asarray(box[0]), np.asarray(box[1])
        m |= ((rest >= lo) & (rest <= hi)).all(axis=1)
    if indices is not None:
        idx = np.asarray(indices, np.int64)
        if idx.size and idx.max() >= P:
            raise UserError(f"scene: particle index {idx.max()} out of range (0..{P - 1})")
        m[idx] = True
    return m


@dataclass
class _Arrays:
    particle_pos: np.ndarray
    particle_grid: np.ndarray
    cells: np.ndarray
    springs: np.ndarray
    rest_length: np.ndarray
    stiffness_scale: Any
    neighbours: int
    cell_size: float
