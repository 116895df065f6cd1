"""``softbody build``: figures, --json, --save, and clean failures (exit 2, no traceback)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from softbody_server.assets import bundled_meshes
from softbody_server.cli import main
from softbody_server.errors import UserError
from softbody_server.geometry.body import build_body

ROOT = Path(__file__).resolve().parent.parent
FIELDS = (
    "particles",
    "cells",
    "springs",
    "vertices",
    "load_ms",
    "voxelize_ms",
    "lattice_ms",
    "attach_ms",
    "build_ms",
    "total_ms",
    "compile_ms",
)


@pytest.fixture(scope="module")
def sphere_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("meshes") / "sphere.obj"
    trimesh.creation.icosphere(subdivisions=3).export(path)
    return path


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "softbody_server", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )


def test_json_figures(sphere_file, capsys):
    assert main(["build", str(sphere_file), "--json", "--resolution", "8"]) == 0
    figures = json.loads(capsys.readouterr().out)
    for field in FIELDS:
        assert field in figures
    body = build_body(sphere_file, resolution=8)
    assert figures["particles"] == body.lattice.particle_count
    assert figures["cells"] == body.lattice.cell_count
    assert figures["springs"] == body.lattice.spring_count
    assert figures["vertices"] == len(body.mesh.vertices) == 642
    assert figures["build_ms"] == pytest.approx(
        figures["voxelize_ms"] + figures["lattice_ms"] + figures["attach_ms"]
    )
    assert figures["total_ms"] >= figures["load_ms"] + figures["build_ms"] - 1e-9


@pytest.mark.parametrize(
    ("options", "expected"),
    [
        (
            ["--grid-size", "0.2", "--voxelizer", "raycast", "--neighbours", "6"],
            {"grid_size": 0.2, "voxelizer": "raycast", "neighbours": 6, "embedding": "trilinear"},
        ),
        (
            ["--resolution", "5", "--neighbours", "18", "--embedding", "corner"],
            {"grid_size": 0.2, "voxelizer": "raster", "neighbours": 18, "embedding": "corner"},
        ),
    ],
)
def test_options_reach_the_build(sphere_file, capsys, options, expected):
    assert main(["build", str(sphere_file), "--json", *options]) == 0
    figures = json.loads(capsys.readouterr().out)
    assert {key: figures[key] for key in expected} == expected


def test_text_output_names_every_stage(sphere_file, capsys):
    assert main(["build", str(sphere_file)]) == 0
    out = capsys.readouterr().out
    for word in (
        "particles",
        "cells",
        "springs",
        "vertices",
        "load",
        "voxelize",
        "lattice",
        "attach",
        "total",
        "compile",
    ):
        assert word in out


def test_save_writes_the_arrays(sphere_file, tmp_path, capsys):
    path = tmp_path / "body.npz"
    assert main(["build", str(sphere_file), "--save", str(path), "--json"]) == 0
    figures = json.loads(capsys.readouterr().out)
    data = np.load(path)
    assert data["particles"].shape == (figures["particles"], 3)
    assert data["cells"].shape == (figures["cells"], 8)
    assert data["springs"].shape == (figures["springs"], 2)
    assert data["rest_length"].shape == (figures["springs"],)
    assert data["cell_centres"].shape == (figures["cells"], 3)
    assert data["vertices"].shape == (figures["vertices"], 3)
    assert data["faces"].shape[1] == 3
    # all in one frame: every cell centre is the mean of its corner particles
    np.testing.assert_allclose(data["particles"][data["cells"]].mean(axis=1), data["cell_centres"])
    assert data["vertices"].min() >= 0 and data["vertices"].max() <= 1


def test_bundled_mesh_by_name(capsys):
    names = sorted(bundled_meshes())
    if not names:
        pytest.skip("no bundled meshes in web_assets/meshes yet")
    assert main(["build", names[0], "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["particles"] > 0


@pytest.mark.parametrize(
    ("args", "problem"),
    [
        (["--grid-size", "0"], "grid size"),
        (["--grid-size", "-1"], "grid size"),
        (["--grid-size", "1e-5"], "too fine"),
        (["--resolution", "0"], "resolution"),
    ],
)
def test_bad_options_exit_2_with_one_line(sphere_file, capsys, args, problem):
    assert main(["build", str(sphere_file), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("softbody: error:") and problem in err and "\n" not in err


def test_mesh_too_small_to_fill_one_cell(tmp_path, capsys):
    path = tmp_path / "ring.stl"
    trimesh.creation.torus(major_radius=1.0, minor_radius=0.2).export(path)
    # one cell whose centre lies in the ring's hole: the ray caster keeps nothing
    assert main(["build", str(path), "--grid-size", "1", "--voxelizer", "raycast"]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "too small to fill one cell" in err


def test_grid_size_and_resolution_exclude_each_other(sphere_file):
    with pytest.raises(SystemExit) as info:
        main(["build", str(sphere_file), "--grid-size", "0.1", "--resolution", "5"])
    assert info.value.code == 2


def test_missing_mesh_is_a_clean_error(capsys):
    assert main(["build", "no-such-mesh-anywhere"]) == 2
    assert "no-such-mesh-anywhere" in capsys.readouterr().err


def test_every_shared_mesh_builds_or_fails_cleanly(shared_meshes):
    built = 0
    for path in sorted(shared_meshes.iterdir()):
        for voxelizer in ("raster", "raycast"):
            try:
                body = build_body(path, voxelizer=voxelizer)
            except UserError as exc:
                assert str(exc).startswith(str(path)) and "\n" not in str(exc)
                continue
            built += 1
            assert body.lattice.particle_count > 0
            assert np.isfinite(body.attachment.coords).all()
    assert built >= 20


@pytest.mark.parametrize(
    "name", ["empty.stl", "nancolor.obj", "soup.stl", "LICENSE-trimesh-models.md"]
)
def test_cli_subprocess_never_shows_a_traceback(shared_meshes, name):
    result = run_cli("build", str(shared_meshes / name), "--json")
    assert "Traceback" not in result.stderr
    if result.returncode == 0:
        assert json.loads(result.stdout)["particles"] > 0
    else:
        assert result.returncode == 2
        assert result.stderr.startswith("softbody: error:") and name in result.stderr
    if name in ("empty.stl", "LICENSE-trimesh-models.md"):
        assert result.returncode == 2
