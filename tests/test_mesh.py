"""Mesh loading: every supported format, normalisation, normals, and clean errors."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from softbody_server.errors import UserError
from softbody_server.geometry.mesh import area_weighted_normals, load_mesh


def sample_box() -> trimesh.Trimesh:
    """A 2 x 1 x 0.5 box away from the origin: normalisation has work to do."""
    box = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    box.apply_translation((10.0, -3.0, 4.0))
    return box


@pytest.mark.parametrize(
    ("suffix", "options"),
    [
        (".obj", {}),
        (".stl", {"file_type": "stl_ascii"}),
        (".stl", {"file_type": "stl"}),  # binary
        (".ply", {}),
        (".off", {}),
        (".glb", {}),
    ],
)
def test_formats_load_normalised(tmp_path, suffix, options):
    box = sample_box()
    path = tmp_path / f"box{suffix}"
    box.export(path, **options)
    mesh = load_mesh(path)
    assert mesh.vertices.dtype == np.float64 and mesh.faces.dtype == np.int32
    assert len(mesh.faces) == 12
    assert len(mesh.vertices) == 8  # STL's three vertices per triangle are welded
    lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    np.testing.assert_allclose(lo, [0.0, 0.25, 0.375], atol=1e-12)
    np.testing.assert_allclose(hi, [1.0, 0.75, 0.625], atol=1e-12)
    assert mesh.scale == pytest.approx(0.5)
    original = mesh.to_original(mesh.vertices)
    np.testing.assert_allclose(np.sort(original, axis=0), np.sort(box.vertices, axis=0), atol=1e-5)
    np.testing.assert_allclose((original - mesh.offset) * mesh.scale, mesh.vertices, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(mesh.normals, axis=1), 1.0)
    assert mesh.source == str(path)


def test_a_scene_is_concatenated_with_its_transforms(tmp_path):
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.creation.box(extents=(1, 1, 1)), node_name="a")
    moved = np.eye(4)
    moved[:3, 3] = (3.0, 0.0, 0.0)
    scene.add_geometry(trimesh.creation.icosphere(subdivisions=1), node_name="b", transform=moved)
    path = tmp_path / "scene.glb"
    scene.export(path)
    mesh = load_mesh(path)
    assert len(mesh.faces) == 12 + 80
    # box from x=-0.5 to the sphere's far side at x=4: longest side 4.5
    assert mesh.scale == pytest.approx(1 / 4.5)
    np.testing.assert_allclose(mesh.to_original(mesh.vertices).min(axis=0)[0], -0.5, atol=1e-6)
    np.testing.assert_allclose(mesh.to_original(mesh.vertices).max(axis=0)[0], 4.0, atol=1e-6)


def test_normals_from_the_file_are_kept(tmp_path):
    path = tmp_path / "tet.obj"
    path.write_text(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\n"
        "vn 0 0 -1\nvn 1 0 0\nvn 0 1 0\nvn 0.6 0 0.8\n"
        "f 1//1 3//3 2//2\nf 1//1 2//2 4//4\nf 1//1 4//4 3//3\nf 2//2 3//3 4//4\n"
    )
    mesh = load_mesh(path)
    assert mesh.normals_from_file
    np.testing.assert_allclose(mesh.normals, [[0, 0, -1], [1, 0, 0], [0, 1, 0], [0.6, 0, 0.8]])


def test_missing_normals_are_area_weighted_face_sums(tmp_path):
    # a fan around vertex 0 whose faces differ in area and angle: the weighting matters
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 3, 0], [0, 0, 1], [-2, -2, 2.0]])
    faces = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [0, 4, 1], [1, 3, 2], [0, 3, 4]])
    path = tmp_path / "fan.ply"
    trimesh.Trimesh(vertices, faces, process=False).export(path)
    mesh = load_mesh(path)
    assert not mesh.normals_from_file
    tri = mesh.vertices[mesh.faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # |n| = 2 * area
    expected = np.zeros_like(mesh.vertices)
    for corner in range(3):
        np.add.at(expected, mesh.faces[:, corner], face_n)
    expected /= np.linalg.norm(expected, axis=1)[:, None]
    np.testing.assert_allclose(mesh.normals, expected, atol=1e-12)
    np.testing.assert_allclose(area_weighted_normals(mesh.vertices, mesh.faces), expected)


def test_sphere_normals_point_outwards(tmp_path):
    path = tmp_path / "sphere.stl"
    trimesh.creation.icosphere(subdivisions=3).export(path)
    mesh = load_mesh(path)
    radial = mesh.vertices - 0.5
    radial /= np.linalg.norm(radial, axis=1)[:, None]
    assert (np.sum(radial * mesh.normals, axis=1) > 0.99).all()


def write(path, content: bytes | str):
    if isinstance(content, str):
        path.write_text(content)
    else:
        path.write_bytes(content)
    return path


BAD = {
    "empty.obj": ("", "empty file"),
    "nofaces.obj": ("v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no triangle faces"),
    "solid.stl": ("solid nothing\nendsolid nothing\n", "no triangle faces"),
    "nan.obj": ("v 0 0 0\nv 1 0 0\nv 0 nan 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\n", "NaN or Inf"),
    "inf.off": ("OFF\n4 2 0\n0 0 0\n1 0 0\n0 inf 0\n0 0 1\n3 0 1 2\n3 0 1 3\n", "NaN or Inf"),
    "flat.obj": ("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3\nf 1 3 4\n", "flat mesh"),
    "point.obj": ("v 1 1 1\nv 1 1 1\nv 1 1 1\nf 1 2 3\n", "coincide"),
    "corrupt.glb": (b"glTF\x02\x00\x00\x00garbage" * 3, "cannot read"),
    "corrupt.ply": (
        b"ply\nformat binary_little_endian 1.0\nelement vertex 9\nend_header\n\x01",
        "read",
    ),
    "notes.txt": ("hello", "unsupported format"),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_files_are_one_line_user_errors(tmp_path, name):
    content, problem = BAD[name]
    path = write(tmp_path / name, content)
    with pytest.raises(UserError) as info:
        load_mesh(path)
    message = str(info.value)
    assert message.startswith(str(path))
    assert problem in message
    assert "\n" not in message


def test_point_cloud_is_rejected(tmp_path):
    path = tmp_path / "cloud.ply"
    trimesh.PointCloud(np.random.default_rng(0).random((50, 3))).export(path)
    with pytest.raises(UserError, match="point cloud"):
        load_mesh(path)


def test_missing_file(tmp_path):
    with pytest.raises(UserError, match="no such file"):
        load_mesh(tmp_path / "nothing.obj")


def test_shared_meshes_load_or_fail_cleanly(shared_meshes):
    for path in sorted(shared_meshes.iterdir()):
        try:
            mesh = load_mesh(path)
        except UserError as exc:
            assert str(exc).startswith(str(path)) and "\n" not in str(exc)
            continue
        assert np.isfinite(mesh.vertices).all()
        assert mesh.vertices.min() >= 0.0 and mesh.vertices.max() <= 1.0
        assert np.isclose((mesh.vertices.max(axis=0) - mesh.vertices.min(axis=0)).max(), 1.0)
