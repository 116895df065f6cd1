"""From a mesh file to an attached soft body: load → voxelise → lattice → attach."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from softbody_server.errors import UserError
from softbody_server.geometry.embedding import MODES, Embedding, attach, embed
from softbody_server.geometry.lattice import Lattice, build_lattice, check_neighbours
from softbody_server.geometry.mesh import Mesh, load_mesh
from softbody_server.geometry.voxelize import METHODS, VoxelGrid, voxelize

# 10 cells along the longest side: about 500-1500 particles for the bundled meshes.
DEFAULT_RESOLUTION = 10
MAX_RESOLUTION = 1000

_compile_ms: float | None = None


@dataclass
class Body:
    """A soft body at rest: the mesh, its voxels, the lattice and the mesh's attachment."""

    mesh: Mesh
    voxels: VoxelGrid
    lattice: Lattice
    attachment: Embedding
    # ms: load, voxelize, lattice, attach, build (= voxelize + lattice + attach), total, compile
    timings: dict[str, float] = field(default_factory=dict)

    def summary(self) -> dict:
        """The figures ``softbody build --json`` prints."""
        t = self.timings
        return {
            "mesh": self.mesh.source,
            "particles": self.lattice.particle_count,
            "cells": self.lattice.cell_count,
            "springs": self.lattice.spring_count,
            "vertices": len(self.mesh.vertices),
            "faces": len(self.mesh.faces),
            "grid_size": self.lattice.cell_size,
            "voxelizer": self.voxels.method,
            "neighbours": self.lattice.neighbours,
            "embedding": self.attachment.mode,
            "load_ms": t["load"],
            "voxelize_ms": t["voxelize"],
            "lattice_ms": t["lattice"],
            "attach_ms": t["attach"],
            "build_ms": t["build"],
            "total_ms": t["total"],
            "compile_ms": t["compile"],
        }


def resolve_grid_size(grid_size: float | None, resolution: int | None) -> float:
    """Cell edge (unit-cube units) from ``grid_size`` or ``resolution`` (cells per longest side)."""
    if grid_size is not None and resolution is not None:
        raise UserError("give either a grid size or a resolution, not both")
    if grid_size is not None:
        try:
            grid_size = float(grid_size)
        except (TypeError, ValueError):
            raise UserError(f"grid size {grid_size!r} is not a number") from None
        if not np.isfinite(grid_size) or grid_size <= 0:
            raise UserError(f"grid size {grid_size:g} must be a positive number")
        if grid_size > 1:
            raise UserError(f"grid size {grid_size:g} is larger than the unit cube (use <= 1)")
        return grid_size
    if resolution is None:
        resolution = DEFAULT_RESOLUTION
    if isinstance(resolution, bool) or not isinstance(resolution, int | np.integer):
        raise UserError(f"resolution {resolution!r} must be a whole number of cells")
    if not 1 <= resolution <= MAX_RESOLUTION:
        raise UserError(f"resolution {resolution} must be between 1 and {MAX_RESOLUTION}")
    return 1.0 / int(resolution)


def warm_up() -> float:
    """Compile (or load from numba's cache) every kernel of the pipeline; ms spent, once."""
    global _compile_ms
    if _compile_ms is not None:
        return 0.0
    start = time.perf_counter()
    # a small tetrahedron, normalised: every kernel sees the dtypes it sees in a real build
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
    faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], dtype=np.int32)
    normals = vertices - 0.25
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    for method in METHODS:
        voxels = voxelize(vertices, faces, 0.25, method=method)
    lattice = build_lattice(voxels.kept, voxels.origin, voxels.cell_size, 26)
    for mode in MODES:
        emb = attach(vertices, normals, lattice, mode)
        for dtype in (np.float32, np.float64):
            out_v = np.empty(vertices.shape, dtype)
            out_n = np.empty(vertices.shape, dtype)
            embed(emb, lattice.particle_pos, out_v, out_n)
    _compile_ms = (time.perf_counter() - start) * 1e3
    return _compile_ms


#: the options of :func:`build_body` a scene body and ``softbody build`` both carry
BODY_OPTIONS = ("grid_size", "resolution", "voxelizer", "neighbours", "embedding")


def body_options(obj) -> dict:
    """:data:`BODY_OPTIONS` read off ``obj`` (a scene ``BodySpec``, parsed CLI arguments)."""
    return {name: getattr(obj, name) for name in BODY_OPTIONS}


def build_body(
    source: str | Path | Mesh,
    *,
    grid_size: float | None = None,
    resolution: int | None = None,
    voxelizer: str = "raster",
    neighbours: int = 26,
    embedding: str = "trilinear",
) -> Body:
    """Build a soft body from a mesh file, a bundled mesh name, or an already loaded :class:`Mesh`.

    ``grid_size``: cell edge in unit-cube units; or ``resolution``: cells along the longest side
    (default :data:`DEFAULT_RESOLUTION`). Timings (ms) exclude JIT compilation, which is
    reported apart as ``compile`` (0 once this process has compiled or loaded the kernels).
    Raises :class:`UserError` naming the file and the problem.
    """
    cell = resolve_grid_size(grid_size, resolution)
    if voxelizer not in METHODS:
        raise UserError(f"voxelizer '{voxelizer}' is unknown (choose {' or '.join(METHODS)})")
    if embedding not in MODES:
        raise UserError(f"embedding '{embedding}' is unknown (choose {' or '.join(MODES)})")
    neighbours = check_neighbours(neighbours)
    compile_ms = warm_up()
    import trimesh  # noqa: F401  (a one-off import is not file parsing: keep it out of load_ms)

    start = time.perf_counter()
    if isinstance(source, Mesh):
        mesh = source
    else:
        from softbody_server.assets import resolve_mesh

        mesh = load_mesh(resolve_mesh(source))
    t_load = time.perf_counter()
    try:
        voxels = voxelize(mesh.vertices, mesh.faces, cell, method=voxelizer)
        t_vox = time.perf_counter()
        lattice = build_lattice(voxels.kept, voxels.origin, voxels.cell_size, neighbours)
        t_lat = time.perf_counter()
        attachment = attach(mesh.vertices, mesh.normals, lattice, embedding)
        t_att = time.perf_counter()
    except UserError as exc:
        raise UserError(f"{mesh.source}: {exc}") from None

    ms = 1e3
    timings = {
        "load": (t_load - start) * ms,
        "voxelize": (t_vox - t_load) * ms,
        "lattice": (t_lat - t_vox) * ms,
        "attach": (t_att - t_lat) * ms,
        "build": (t_att - t_load) * ms,
        "total": (t_att - start) * ms,
        "compile": compile_ms,
    }
    return Body(mesh=mesh, voxels=voxels, lattice=lattice, attachment=attachment, timings=timings)
