"""Generate the bundled assets in ``web_assets/``: meshes the project makes itself, volume textures.

    python scripts/make_assets.py            # rewrite web_assets/meshes and web_assets/textures

Meshes (binary PLY, normalised to the unit cube, y up): ``cube`` (subdivided, watertight),
``sphere`` (icosphere), ``torus`` and ``bunny`` (an animal-like body: a smooth union of ellipsoids
for body, head, ears, legs and tail, meshed with marching cubes). Textures: ``checker``,
``marble`` and ``wood`` as ``(64, 64, 64, 3) uint8`` ``.npy`` volumes. Needs scikit-image (only
this script; the product does not).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import trimesh

from softbody_server.textures import TEXTURE_NAMES, make_texture

ROOT = Path(__file__).resolve().parent.parent / "web_assets"


def _normalise(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    lo, hi = mesh.bounds
    scale = 1.0 / float((hi - lo).max())
    mesh.apply_translation(-(lo + hi) / 2)
    mesh.apply_scale(scale)
    mesh.apply_translation([0.5, 0.5, 0.5])
    return mesh


def _smooth_union(d: list[np.ndarray], k: float) -> np.ndarray:
    """Polynomial smooth minimum of signed distances (blends the parts into one skin)."""
    out = d[0]
    for di in d[1:]:
        h = np.clip(0.5 + 0.5 * (di - out) / k, 0.0, 1.0)
        out = di * (1 - h) + out * h - k * h * (1 - h)
    return out


def _ellipsoid(p: np.ndarray, centre, radii) -> np.ndarray:
    """Approximate signed distance to an axis-aligned ellipsoid."""
    q = (p - np.asarray(centre)) / np.asarray(radii)
    return (np.linalg.norm(q, axis=-1) - 1.0) * min(radii)


def make_bunny(n: int = 100) -> trimesh.Trimesh:
    from skimage.measure import marching_cubes

    c = np.linspace(-1.0, 1.5, n)
    p = np.stack(np.meshgrid(c, c, c, indexing="ij"), axis=-1)
    parts = [
        _ellipsoid(p, (0.0, 0.0, 0.0), (0.75, 0.55, 0.55)),  # body
        _ellipsoid(p, (0.7, 0.45, 0.0), (0.38, 0.34, 0.34)),  # head
        _ellipsoid(p, (0.72, 1.0, 0.14), (0.1, 0.38, 0.06)),  # ears
        _ellipsoid(p, (0.72, 1.0, -0.14), (0.1, 0.38, 0.06)),
        _ellipsoid(p, (0.35, -0.5, 0.25), (0.14, 0.2, 0.12)),  # front paws
        _ellipsoid(p, (0.35, -0.5, -0.25), (0.14, 0.2, 0.12)),
        _ellipsoid(p, (-0.45, -0.4, 0.33), (0.36, 0.26, 0.16)),  # haunches
        _ellipsoid(p, (-0.45, -0.4, -0.33), (0.36, 0.26, 0.16)),
        _ellipsoid(p, (-0.8, 0.15, 0.0), (0.16, 0.16, 0.16)),  # tail
    ]
    field = _smooth_union(parts, 0.12)
    verts, faces, _, _ = marching_cubes(field, level=0.0, spacing=(c[1] - c[0],) * 3)
    mesh = trimesh.Trimesh(verts, faces[:, ::-1], process=True)
    mesh.fix_normals()
    return mesh


def make_meshes() -> dict[str, trimesh.Trimesh]:
    cube = trimesh.creation.box(extents=(1, 1, 1)).subdivide_to_size(1.0 / 12, max_iter=8)
    return {
        "cube": cube,
        "sphere": trimesh.creation.icosphere(subdivisions=4, radius=0.5),
        "torus": trimesh.creation.torus(
            major_radius=0.35, minor_radius=0.15, major_sections=64, minor_sections=32
        ),
        "bunny": make_bunny(),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT)
    args = parser.parse_args()
    (args.out / "meshes").mkdir(parents=True, exist_ok=True)
    (args.out / "textures").mkdir(parents=True, exist_ok=True)
    for name, mesh in make_meshes().items():
        mesh = _normalise(mesh)
        assert mesh.is_watertight, name
        path = args.out / "meshes" / f"{name}.ply"
        path.write_bytes(mesh.export(file_type="ply", encoding="binary"))
        print(f"{path}: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces")
    for name in TEXTURE_NAMES:
        path = args.out / "textures" / f"{name}.npy"
        np.save(path, make_texture(name))
        print(f"{path}: 64^3 RGB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
