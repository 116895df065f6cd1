"""Attachment: both modes reproduce the mesh at rest and under any affine deformation."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from softbody_server.errors import UserError
from softbody_server.geometry.body import build_body
from softbody_server.geometry.embedding import attach, embed
from softbody_server.geometry.lattice import block_lattice
from softbody_server.geometry.mesh import Mesh, area_weighted_normals


def sphere_mesh(subdivisions: int = 3) -> Mesh:
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    vertices = (sphere.vertices + 1.0) / 2.0
    faces = sphere.faces.astype(np.int32)
    return Mesh(
        vertices=vertices,
        faces=faces,
        normals=area_weighted_normals(vertices, faces),
        scale=0.5,
        offset=np.full(3, -1.0),
        source="icosphere",
    )


def rebuild(body, positions, dtype=np.float64):
    out_v = np.empty(body.mesh.vertices.shape, dtype)
    out_n = np.empty(body.mesh.vertices.shape, dtype)
    embed(body.attachment, positions, out_v, out_n)
    return out_v, out_n


BODIES = [
    ("raster", "trilinear"),
    ("raster", "corner"),
    ("raycast", "trilinear"),  # surface vertices outside kept cells: nearest-cell extrapolation
    ("raycast", "corner"),
]


@pytest.mark.parametrize(("voxelizer", "mode"), BODIES)
def test_rest_positions_reproduce_vertices_and_normals(voxelizer, mode):
    body = build_body(sphere_mesh(), resolution=9, voxelizer=voxelizer, embedding=mode)
    vertices, normals = rebuild(body, body.lattice.particle_pos)
    np.testing.assert_allclose(vertices, body.mesh.vertices, atol=1e-6, rtol=0)
    np.testing.assert_allclose(normals, body.mesh.normals, atol=1e-6, rtol=0)
    v32, n32 = rebuild(body, body.lattice.particle_pos, np.float32)
    np.testing.assert_allclose(v32, body.mesh.vertices, atol=1e-6, rtol=0)
    np.testing.assert_allclose(n32, body.mesh.normals, atol=1e-6, rtol=0)


@pytest.mark.parametrize(("voxelizer", "mode"), BODIES)
def test_affine_deformation_is_reproduced_exactly(voxelizer, mode):
    body = build_body(sphere_mesh(), resolution=7, voxelizer=voxelizer, embedding=mode)
    rng = np.random.default_rng(7)
    a = np.eye(3) + 0.4 * rng.standard_normal((3, 3))  # shear + stretch + rotation
    assert np.linalg.det(a) > 0.1
    b = rng.standard_normal(3)
    deformed = body.lattice.particle_pos @ a.T + b
    vertices, normals = rebuild(body, deformed)
    np.testing.assert_allclose(vertices, body.mesh.vertices @ a.T + b, atol=1e-9, rtol=0)
    expected = body.mesh.normals @ np.linalg.inv(a)  # n' ~ A^-T n
    expected /= np.linalg.norm(expected, axis=1)[:, None]
    np.testing.assert_allclose(normals, expected, atol=1e-9, rtol=0)


def test_trilinear_is_smooth_where_corner_is_not():
    """Bend the lattice: trilinear stays continuous across cell faces; the corner frame jumps."""
    lattice = block_lattice(4, spacing=1.0 / 3, neighbours=6)
    x = np.linspace(0.01, 0.99, 400)
    line = np.stack([x, np.full_like(x, 0.5), np.full_like(x, 0.5)], axis=1)
    normals = np.tile([0.0, 1.0, 0.0], (len(x), 1))
    bent = lattice.particle_pos.copy()
    bent[:, 1] += 0.3 * lattice.particle_pos[:, 0] ** 2 * lattice.particle_pos[:, 1]
    jumps = {}
    for mode in ("trilinear", "corner"):
        emb = attach(line, normals, lattice, mode)
        out_v, out_n = np.empty_like(line), np.empty_like(line)
        embed(emb, bent, out_v, out_n)
        jumps[mode] = np.abs(np.diff(out_v[:, 1])).max()
    assert jumps["trilinear"] < 1e-3
    assert jumps["corner"] > 5 * jumps["trilinear"]


def test_vertices_far_from_every_cell_attach_to_the_nearest():
    lattice = block_lattice(3, spacing=0.1, neighbours=26)
    far = np.array([[0.5, 0.1, 0.1], [-0.4, -0.3, 0.05], [0.1, 0.1, 0.1]])
    normals = np.tile([1.0, 0.0, 0.0], (3, 1))
    emb = attach(far, normals, lattice)
    centres = lattice.cell_centres[emb.vertex_cell]
    for v, centre in zip(far, centres, strict=True):
        assert np.linalg.norm(v - centre) == pytest.approx(
            np.linalg.norm(lattice.cell_centres - v, axis=1).min()
        )
    out_v, out_n = np.empty_like(far), np.empty_like(far)
    embed(emb, lattice.particle_pos, out_v, out_n)
    np.testing.assert_allclose(out_v, far, atol=1e-12)


def test_unknown_mode_is_a_user_error():
    lattice = block_lattice(2, spacing=1.0)
    with pytest.raises(UserError, match="embedding"):
        attach(np.zeros((1, 3)), np.ones((1, 3)), lattice, mode="barycentric")
