"""Bundled assets are present (also inside a built wheel) and the volume textures behave."""

from __future__ import annotations

import subprocess
import sys
import zipfile

import numpy as np
import pytest

from softbody_server.assets import bundled_meshes, bundled_textures, resolve_mesh
from softbody_server.errors import UserError
from softbody_server.textures import (
    TEXTURE_NAMES,
    load_texture,
    load_volume,
    make_texture,
    sample_trilinear,
)


def test_bundled_meshes_and_textures_exist():
    assert {"cube", "sphere", "torus", "bunny"} <= set(bundled_meshes())
    assert set(TEXTURE_NAMES) <= set(bundled_textures())
    assert resolve_mesh("bunny").suffix == ".ply"
    with pytest.raises(UserError, match="no bundled mesh"):
        resolve_mesh("no-such-mesh")


def test_bundled_textures_match_generator():
    for name in TEXTURE_NAMES:
        np.testing.assert_array_equal(load_texture(name), make_texture(name))


def test_sampling_hits_texel_centres_and_repeats():
    vol = make_texture("marble", size=16)
    i, j, k = 3, 9, 14
    centre = (np.array([[i, j, k]]) + 0.5) / 16
    np.testing.assert_array_equal(sample_trilinear(vol, centre)[0], vol[i, j, k])
    uvw = np.random.default_rng(0).random((200, 3))
    shifted = uvw + np.array([1.0, -2.0, 3.0])
    np.testing.assert_array_equal(sample_trilinear(vol, uvw), sample_trilinear(vol, shifted))


def test_sampling_is_linear_between_texels():
    vol = np.zeros((2, 1, 1, 3), dtype=np.uint8)
    vol[1] = 200
    # halfway between texel centres 0.25 and 0.75 along x
    assert sample_trilinear(vol, np.array([[0.5, 0.5, 0.5]]))[0, 0] == 100


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (np.zeros((4, 4)), "expected shape"),
        (np.full((4, 4, 4), np.nan), "NaN"),
        (np.full((4, 4, 4, 3), 300, dtype=np.int32), "0..255"),
    ],
)
def test_load_volume_rejects_bad_arrays(tmp_path, content, message):
    path = tmp_path / "bad.npy"
    np.save(path, content)
    with pytest.raises(UserError, match=message):
        load_volume(path)


def test_load_volume_rejects_non_npy(tmp_path):
    path = tmp_path / "bad.npy"
    path.write_bytes(b"not an array")
    with pytest.raises(UserError, match="bad.npy"):
        load_volume(path)


@pytest.mark.slow
def test_wheel_contains_web_assets(tmp_path):
    root = __import__("pathlib").Path(__file__).resolve().parent.parent
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path), str(root)],
        check=True,
    )
    (wheel,) = tmp_path.glob("softbody_server-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for mesh in ("cube", "sphere", "torus", "bunny"):
        assert f"softbody_server/web_assets/meshes/{mesh}.ply" in names
    for tex in TEXTURE_NAMES:
        assert f"softbody_server/web_assets/textures/{tex}.npy" in names
