"""Synthetic bodies for renderer tests, benchmarks and pictures (no physics needed).

:func:`block_body` makes the :class:`~softbody_server.protocol.Topology` and a matching
:class:`~softbody_server.protocol.Frame` of an ``n³`` particle block spanning the unit
cube with 26-neighbour springs, plus a UV sphere mesh of about ``mesh_vertices`` vertices inside
it (texture coordinates = its undeformed positions).
"""

from __future__ import annotations

import math

import numpy as np

from softbody_server import protocol as p
from softbody_server.client.sources import MeshFrame


def block_lattice_arrays(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(positions (n³,3) float32 [m], cells (C,8) int32, springs (S,2) int32)`` of an
    ``n × n × n`` block over ``[0, 1]³``; particles in lexicographic order, 26 neighbours
    (``geometry.lattice.block_lattice``, the one block builder)."""
    from softbody_server.geometry.lattice import block_lattice

    lat = block_lattice(n, spacing=1.0 / max(n - 1, 1), neighbours=26)
    return lat.particle_pos.astype(np.float32), lat.cells, lat.springs


def sphere_mesh(vertex_count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A UV sphere of radius 0.45 about (0.5, 0.5, 0.5): ``(vertices (V,3) float32, normals
    (V,3) float32, faces (F,3) int32)`` with ``V ≈ vertex_count``."""
    rings = max(3, int(math.sqrt(vertex_count / 2)))
    segments = max(3, vertex_count // rings)
    theta = np.linspace(0, np.pi, rings)[:, None]
    phi = np.linspace(0, 2 * np.pi, segments, endpoint=False)[None, :]
    normals = np.stack(
        [np.sin(theta) * np.cos(phi), np.cos(theta) + 0 * phi, np.sin(theta) * np.sin(phi)],
        axis=-1,
    ).reshape(-1, 3)
    vertices = 0.5 + 0.45 * normals
    r, s = np.meshgrid(np.arange(rings - 1), np.arange(segments), indexing="ij")
    a = r * segments + s
    b = r * segments + (s + 1) % segments
    c, d = a + segments, b + segments
    faces = np.concatenate([np.stack([a, c, b], -1), np.stack([b, c, d], -1)]).reshape(-1, 3)
    # counter-clockwise seen from outside (front faces), whatever the parametrisation's handedness
    tri = vertices[faces]
    area_normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    if np.sum(area_normals * (tri.mean(axis=1) - 0.5)) < 0:
        faces = faces[:, ::-1]
    return vertices.astype(np.float32), normals.astype(np.float32), faces.astype(np.int32)


def block_body(n: int = 8, *, mesh_vertices: int = 2000) -> tuple[p.Topology, MeshFrame]:
    """Topology and an undeformed frame (all outputs, stress rising along x) of a synthetic
    body; the sphere mesh comes with the frame (it is not attached to the lattice)."""
    positions, cells, springs = block_lattice_arrays(n)
    vertices, normals, faces = sphere_mesh(mesh_vertices)
    topology = p.Topology(
        version=1,
        rest_positions=positions,
        alive=np.ones(len(positions), np.uint8),
        cells=cells,
        springs=springs,
        mesh_rest=vertices,
        faces=faces,
        cell_size=1.0 / max(n - 1, 1),
    )
    frame = p.Frame(
        seq=1,
        time=0.0,
        topology_version=1,
        positions=positions.copy(),
        particle_stress=positions[:, 0].copy(),
        spring_stress=positions[springs, 0].mean(axis=1).astype(np.float32),
    )
    return topology, MeshFrame(frame, vertices.copy(), normals.copy())
