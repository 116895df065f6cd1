"""Voxelisers: both agree with each other and with trimesh's point-in-mesh test away from the
surface; the raster border is gap-free; open meshes behave as documented."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from softbody_server.errors import UserError
from softbody_server.geometry.mesh import load_mesh
from softbody_server.geometry.voxelize import (
    BORDER,
    INSIDE,
    MAX_CELLS,
    NOT_SPECIFIED,
    OUTSIDE,
    voxelize,
)


def normalised(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The mesh scaled and centred into the unit cube, like load_mesh does."""
    lo, hi = mesh.bounds
    longest = (hi - lo).max()
    vertices = (mesh.vertices - ((lo + hi) / 2 - 0.5 * longest)) / longest
    return trimesh.Trimesh(vertices, mesh.faces, process=False)


def far_cells(mesh: trimesh.Trimesh, centres: np.ndarray, h: float) -> np.ndarray:
    """Mask of the cell centres certainly farther than one cell edge ``h`` from the surface.

    Lower bound of the distance: distance to the nearest vertex of a copy subdivided to edges
    shorter than h/4, minus that edge length (every surface point is that close to a vertex).
    """
    fine_v, fine_f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, h / 4)
    edge = np.linalg.norm(fine_v[fine_f] - fine_v[np.roll(fine_f, 1, axis=1)], axis=2).max()
    distance, _ = cKDTree(fine_v).query(centres)
    return distance - edge > h


def watertight_meshes() -> dict[str, trimesh.Trimesh]:
    rotation = trimesh.transformations.rotation_matrix(0.7, [1, 2, 3])
    box = trimesh.creation.box(extents=(1.0, 0.6, 0.8))
    tilted = box.copy()
    tilted.apply_transform(rotation)
    return {
        "icosphere": trimesh.creation.icosphere(subdivisions=3),
        "torus": trimesh.creation.torus(major_radius=1.0, minor_radius=0.35),
        "box": box,  # faces on cell boundaries: exercises the tie rules
        "tilted_box": tilted,
        "capsule": trimesh.creation.capsule(height=1.0, radius=0.3),
    }


@pytest.mark.parametrize("name", sorted(watertight_meshes()))
@pytest.mark.parametrize("resolution", [7, 16, 25])
def test_voxelisers_agree_with_trimesh_away_from_surface(name, resolution):
    mesh = normalised(watertight_meshes()[name])
    assert mesh.is_watertight
    h = 1.0 / resolution
    raster = voxelize(mesh.vertices, mesh.faces, h, method="raster")
    raycast = voxelize(mesh.vertices, mesh.faces, h, method="raycast")
    assert raster.shape == raycast.shape
    np.testing.assert_array_equal(raster.origin, raycast.origin)
    centres = raster.cell_centres().reshape(-1, 3)
    far = far_cells(mesh, centres, h)
    assert far.sum() > 20
    truth = mesh.contains(centres[far])
    if resolution >= 16:  # the torus' tube is too thin for far-inside cells at 7
        assert truth.any()
    raster_kept = raster.kept.reshape(-1)[far]
    raycast_kept = raycast.kept.reshape(-1)[far]
    assert np.array_equal(raster_kept, truth), f"raster wrong at {np.sum(raster_kept != truth)}"
    assert np.array_equal(raycast_kept, truth), f"raycast wrong at {np.sum(raycast_kept != truth)}"


@pytest.mark.parametrize("file", ["unit_sphere.STL", "torus.STL", "rabbit.obj", "fandisk.obj"])
def test_voxelisers_agree_on_shared_watertight_meshes(shared_meshes, file):
    loaded = load_mesh(shared_meshes / file)
    mesh = trimesh.Trimesh(loaded.vertices, loaded.faces, process=False)
    h = 1.0 / 14
    raster = voxelize(loaded.vertices, loaded.faces, h, method="raster")
    raycast = voxelize(loaded.vertices, loaded.faces, h, method="raycast", rays=5)
    centres = raster.cell_centres().reshape(-1, 3)
    far = far_cells(mesh, centres, h)
    truth = mesh.contains(centres[far])
    np.testing.assert_array_equal(raster.kept.reshape(-1)[far], truth)
    np.testing.assert_array_equal(raycast.kept.reshape(-1)[far], truth)


def test_every_cell_is_classified_and_the_padding_is_outside():
    mesh = normalised(trimesh.creation.icosphere(subdivisions=2))
    for method in ("raster", "raycast"):
        grid = voxelize(mesh.vertices, mesh.faces, 0.1, method=method)
        assert not (grid.state == NOT_SPECIFIED).any()
        for axis in range(3):
            for side in (0, -1):
                assert (np.take(grid.state, side, axis=axis) == OUTSIDE).all()
        assert grid.shape == (12, 12, 12)  # 10 cells + 1 of padding on each side
    raster = voxelize(mesh.vertices, mesh.faces, 0.1, method="raster")
    assert (raster.state == BORDER).any() and (raster.state == INSIDE).any()


@pytest.mark.parametrize("resolution", [5, 23, 57])
def test_raster_border_leaves_no_gap_a_6_connected_path_could_cross(resolution):
    """Every cell the triangle passes through is Border, except cells it only clips in a sliver
    that misses the cell's centre and its six face centres (a 6-connected path of cells runs
    through exactly those points, so it can never slip through the border)."""
    vertices = np.array([[0.02, 0.1, 0.9], [0.97, 0.03, 0.4], [0.3, 0.99, 0.05]])
    h = 1.0 / resolution
    grid = voxelize(vertices, np.array([[0, 1, 2]]), h, method="raster")
    w = np.random.default_rng(0).dirichlet((1.0, 1.0, 1.0), size=200_000)
    cells = np.floor((w @ vertices - grid.origin) / h).astype(int)
    missed = np.unique(cells[grid.state[tuple(cells.T)] != BORDER], axis=0)
    normal = np.cross(vertices[1] - vertices[0], vertices[2] - vertices[0])
    star = np.concatenate([np.zeros((1, 3)), np.eye(3), -np.eye(3)])
    points = grid.origin + (missed[:, None, :] + 0.5 + star[None] / 2) * h
    side = np.sign((points - vertices[0]) @ normal)
    assert (side != 0).all() and (side == side[:, :1]).all()
    assert len(missed) < 0.2 * (grid.state == BORDER).sum()


def test_a_hole_smaller_than_a_cell_is_closed():
    sphere = normalised(trimesh.creation.icosphere(subdivisions=4))
    h = 0.1
    closed = voxelize(sphere.vertices, sphere.faces, h, method="raster")
    holed = voxelize(sphere.vertices, sphere.faces[5:], h, method="raster")  # 5 small faces gone
    assert (holed.state == INSIDE).sum() > 100
    np.testing.assert_array_equal(holed.state, closed.state)


def test_a_hole_larger_than_a_cell_leaves_a_deterministic_shell():
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    v, f = trimesh.remesh.subdivide_to_size(box.vertices, box.faces, 0.05)
    mesh = normalised(trimesh.Trimesh(v, f, process=False))
    centroids = mesh.triangles_center
    open_top = mesh.faces[centroids[:, 1] < 1.0 - 1e-9]  # remove the whole top face
    grid = voxelize(mesh.vertices, open_top, 0.1, method="raster")
    assert not (grid.state == INSIDE).any()  # the fill went in through the hole
    assert (grid.state == BORDER).sum() > 0
    shuffled = open_top[np.random.default_rng(1).permutation(len(open_top))]
    again = voxelize(mesh.vertices, shuffled, 0.1, method="raster")
    np.testing.assert_array_equal(grid.state, again.state)


def test_inverted_orientation_still_counts_as_inside_for_raycast():
    sphere = normalised(trimesh.creation.icosphere(subdivisions=2))
    inverted = sphere.faces[:, ::-1]
    a = voxelize(sphere.vertices, sphere.faces, 0.1, method="raycast")
    b = voxelize(sphere.vertices, inverted, 0.1, method="raycast")
    np.testing.assert_array_equal(a.state, b.state)


def test_bad_parameters_are_user_errors():
    sphere = normalised(trimesh.creation.icosphere(subdivisions=1))
    v, f = sphere.vertices, sphere.faces
    for bad in (0.0, -0.1, float("nan"), float("inf")):
        with pytest.raises(UserError, match="grid size"):
            voxelize(v, f, bad)
    with pytest.raises(UserError, match=str(MAX_CELLS)):
        voxelize(v, f, 1e-3)
    with pytest.raises(UserError, match="absurdly fine"):
        voxelize(v, f, 1e-300)
    with pytest.raises(UserError, match="odd"):
        voxelize(v, f, 0.1, method="raycast", rays=4)
    with pytest.raises(UserError, match="unknown"):
        voxelize(v, f, 0.1, method="octree")
    bad_v = v.copy()
    bad_v[3, 1] = np.nan
    with pytest.raises(UserError, match="NaN"):
        voxelize(bad_v, f, 0.1)
    with pytest.raises(UserError, match="out of range"):
        voxelize(v, f + len(v), 0.1)
    with pytest.raises(UserError, match="no triangle"):
        voxelize(v, f[:0], 0.1)
