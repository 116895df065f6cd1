"""Procedural 3D volume textures over the unit cube, and trilinear repeating sampling.

A volume is an ``(n, n, n, 3) uint8`` RGB array indexed ``[i, j, k]`` along ``x, y, z``; texel
``(i, j, k)`` covers ``[i/n, (i+1)/n)`` and its centre is at ``(i + 0.5) / n``. Texture
coordinates are undeformed positions in the normalised unit-cube frame; the volume repeats in all
directions (like ``GL_REPEAT`` with ``GL_LINEAR`` in the native client), so both viewers show the
same colours.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from softbody_server.errors import UserError

TEXTURE_NAMES = ("checker", "marble", "wood")
MAX_VOLUME_SIDE = 256


def _grid(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    c = (np.arange(n, dtype=np.float64) + 0.5) / n
    return np.meshgrid(c, c, c, indexing="ij")


def _periodic_noise(n: int, periods: int, seed: int) -> np.ndarray:
    """Smooth value noise on the n³ texel grid, tiling with period 1 (seamless repeat)."""
    rng = np.random.default_rng(seed)
    lattice = rng.random((periods, periods, periods))
    x, y, z = _grid(n)
    p = np.stack([x, y, z], axis=-1) * periods
    i0 = np.floor(p).astype(np.int64)
    f = p - i0
    f = f * f * (3.0 - 2.0 * f)  # smoothstep: C1 continuous value noise
    out = np.zeros((n, n, n))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = (
                    (f[..., 0] if dx else 1 - f[..., 0])
                    * (f[..., 1] if dy else 1 - f[..., 1])
                    * (f[..., 2] if dz else 1 - f[..., 2])
                )
                idx = (i0 + np.array([dx, dy, dz])) % periods
                out += w * lattice[idx[..., 0], idx[..., 1], idx[..., 2]]
    return out


def _turbulence(n: int, seed: int) -> np.ndarray:
    return sum(_periodic_noise(n, 4 * 2**o, seed + o) / 2**o for o in range(4)) / 1.875


def _mix(a, b, t: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    return a + (b - a) * t[..., None]


def make_texture(name: str, size: int = 64) -> np.ndarray:
    """A procedural volume, ``(size, size, size, 3) uint8``.

    ``checker``: 4×4×4 alternating cubes; ``marble``: veins from a sine of turbulent noise;
    ``wood``: rings around the y axis perturbed by noise. All tile with period 1.
    """
    if name not in TEXTURE_NAMES:
        raise UserError(f"unknown texture {name!r} (choose from {', '.join(TEXTURE_NAMES)})")
    x, y, z = _grid(size)
    if name == "checker":
        parity = (np.floor(x * 4) + np.floor(y * 4) + np.floor(z * 4)) % 2
        rgb = _mix((230, 200, 60), (40, 90, 200), parity)
    elif name == "marble":
        t = 0.5 + 0.5 * np.sin(2 * np.pi * (2 * x + y) + 6.0 * _turbulence(size, 7))
        rgb = _mix((235, 235, 228), (70, 80, 95), t**3)
    else:  # wood: rings about the vertical axis through the cube's centre, periodic in x and z
        r = np.sqrt(np.sin(np.pi * x) ** 2 + np.sin(np.pi * z) ** 2)
        t = (r * 6.0 + 0.8 * _turbulence(size, 11)) % 1.0
        rgb = _mix((205, 150, 85), (110, 60, 25), np.clip(t * 1.3, 0, 1) ** 2)
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)


def load_volume(path: str | Path) -> np.ndarray:
    """Read a user's ``.npy`` volume: ``(n,n,n)`` grey or ``(n,n,n,3|4)`` colour.

    uint8 values, or floats in [0, 1].

    Returns ``(n, n, n, 3) uint8``. Raises :class:`UserError` naming the file and the problem.
    """
    path = Path(path)
    try:
        arr = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise UserError(f"{path}: no such file") from None
    except Exception as exc:  # noqa: BLE001 - any parse failure is the user's file
        raise UserError(f"{path}: not a readable .npy array ({type(exc).__name__})") from None
    return validate_volume(arr, str(path))


def validate_volume(arr: np.ndarray, label: str = "volume") -> np.ndarray:
    """Check and convert an array to ``(n1, n2, n3, 3) uint8`` (see :func:`load_volume`)."""
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "uifb":
        raise UserError(f"{label}: expected a numeric array")
    if arr.ndim == 3:
        arr = np.repeat(arr[..., None], 3, axis=-1)
    if arr.ndim != 4 or arr.shape[-1] not in (3, 4) or min(arr.shape[:3]) < 1:
        raise UserError(f"{label}: expected shape (n,n,n) or (n,n,n,3|4), got {arr.shape}")
    if max(arr.shape[:3]) > MAX_VOLUME_SIDE:
        raise UserError(f"{label}: volume side {max(arr.shape[:3])} exceeds {MAX_VOLUME_SIDE}")
    arr = arr[..., :3]
    if arr.dtype.kind == "f":
        if not np.isfinite(arr).all():
            raise UserError(f"{label}: contains NaN or Inf")
        scale = 255.0 if arr.max(initial=0) <= 1.0 else 1.0
        arr = np.clip(np.rint(arr * scale), 0, 255)
    elif arr.min(initial=0) < 0 or arr.max(initial=0) > 255:
        raise UserError(f"{label}: integer values must lie in 0..255")
    return np.ascontiguousarray(arr, dtype=np.uint8)


def load_texture(name_or_path: str | Path) -> np.ndarray:
    """A bundled texture by name (``web_assets/textures/<name>.npy``), else a ``.npy`` path."""
    from softbody_server.assets import bundled_textures

    textures = bundled_textures()
    if str(name_or_path) in textures:
        return load_volume(textures[str(name_or_path)])
    if str(name_or_path) in TEXTURE_NAMES:
        return make_texture(str(name_or_path))
    return load_volume(name_or_path)


def sample_trilinear(volume: np.ndarray, uvw: np.ndarray) -> np.ndarray:
    """Sample a volume trilinearly with repeat wrapping, as ``GL_LINEAR`` + ``GL_REPEAT`` do.

    volume: ``(n1, n2, n3, 3) uint8``; uvw: ``(V, 3)`` texture coordinates (unit-cube frame).
    Returns ``(V, 3) uint8``.
    """
    vol = volume.astype(np.float32)
    shape = np.array(volume.shape[:3])
    p = np.asarray(uvw, dtype=np.float64) * shape - 0.5
    i0 = np.floor(p).astype(np.int64)
    f = (p - i0).astype(np.float32)
    out = np.zeros((len(p), volume.shape[3]), dtype=np.float32)
    for corner in range(8):
        d = np.array([(corner >> a) & 1 for a in range(3)])
        idx = (i0 + d) % shape
        w = np.prod(np.where(d == 1, f, 1.0 - f), axis=1)
        out += w[:, None] * vol[idx[:, 0], idx[:, 1], idx[:, 2]]
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)
