"""Loading a triangle mesh and normalising it into the unit cube (method.md §4, steps 1–2).

Every format trimesh reads that the product supports (OBJ, STL ASCII/binary, PLY, OFF, GLB/glTF)
goes through :func:`load_mesh`, which validates everything before any compiled kernel sees the
arrays: a bad file becomes a one-line :class:`~softbody_server.errors.UserError`, never a crash.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from softbody_server.assets import is_file
from softbody_server.errors import UserError

SUPPORTED_SUFFIXES = (".obj", ".stl", ".ply", ".off", ".glb", ".gltf")

# A mesh whose smallest side is below this fraction of its longest side has no volume to fill.
FLAT_RATIO = 1e-6


@dataclass
class Mesh:
    """A triangle mesh in the normalised frame (the unit cube, y up).

    ``normalised = (original - offset) * scale``; :meth:`to_original` maps back to file units.
    """

    vertices: np.ndarray  # (V, 3) float64, normalised frame [m]
    faces: np.ndarray  # (F, 3) int32 vertex indices
    normals: np.ndarray  # (V, 3) float64 unit vertex normals
    scale: float  # normalised units per file unit
    offset: np.ndarray  # (3,) float64 in file units
    source: str  # the file it came from (or a label)
    normals_from_file: bool = False

    def to_original(self, points: np.ndarray) -> np.ndarray:
        """Normalised-frame points (N, 3) back to the file's units."""
        return np.asarray(points, dtype=np.float64) / self.scale + self.offset


def area_weighted_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per-vertex sum of the faces' area-weighted normals, normalised (the thesis's rule).

    The cross product of two edges is the face normal times twice the area, so summing it is
    the area weighting. Vertices whose sum vanishes (isolated or on zero-area faces) get +y.
    """
    tri = vertices[faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = np.zeros_like(vertices)
    for corner in range(3):
        np.add.at(normals, faces[:, corner], face_n)
    return normalise_rows(normals)


def normalise_rows(vectors: np.ndarray) -> np.ndarray:
    """Rows scaled to unit length; zero (or non-finite) rows become +y."""
    length = np.linalg.norm(vectors, axis=1)
    good = np.isfinite(length) & (length > 1e-300)
    out = np.zeros_like(vectors)
    out[good] = vectors[good] / length[good, None]
    out[~good] = (0.0, 1.0, 0.0)
    return out


def _read_parts(path: Path) -> list[tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
    """(vertices, faces, file normals or None) for every triangle geometry in the file."""
    import trimesh

    try:
        loaded = trimesh.load(str(path), process=False)
    except Exception as exc:  # trimesh raises many types for corrupt files
        raise UserError(f"{path}: cannot read the file ({_one_line(exc)})") from None
    if isinstance(loaded, trimesh.Scene):
        try:
            geoms = loaded.dump(concatenate=False)  # transforms applied
        except Exception as exc:
            raise UserError(f"{path}: cannot read the scene ({_one_line(exc)})") from None
    else:
        geoms = [loaded]
    parts = []
    for geom in geoms:
        if not isinstance(geom, trimesh.Trimesh):
            continue
        vertices = np.asarray(geom.vertices, dtype=np.float64)
        faces = np.asarray(geom.faces)
        if len(faces) == 0 or len(vertices) == 0:
            continue
        # trimesh keeps normals in its cache only when the file provided them
        normals = None
        if "vertex_normals" in geom._cache:
            normals = np.asarray(geom._cache["vertex_normals"], dtype=np.float64)
            if normals.shape != vertices.shape:
                normals = None
        parts.append((vertices, faces, normals))
    return parts


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


def _weld(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices with identical coordinates (STL stores three per triangle)."""
    unique, inverse = np.unique(vertices, axis=0, return_inverse=True)
    if len(unique) == len(vertices):
        return vertices, faces
    return unique, inverse.reshape(-1)[faces]


def load_mesh(path: str | Path) -> Mesh:
    """Read a triangle mesh and scale + centre it into the unit cube.

    The longest side of the bounding box spans exactly ``[0, 1]``; the other axes are centred
    at 0.5. Vertex normals come from the file when it has them, otherwise they are the
    normalised area-weighted sums of the face normals. Raises :class:`UserError` (one line,
    naming the file) for a missing, empty, unsupported or corrupt file, a point cloud, no faces,
    NaN/Inf coordinates, bad face indices, coincident vertices or a flat (zero-volume) mesh.
    """
    path = Path(path)
    if not is_file(path):
        raise UserError(f"{path}: no such file")
    if path.suffix.lower() not in SUPPORTED_SUFFIXES:
        raise UserError(
            f"{path}: unsupported format '{path.suffix or '(none)'}' "
            f"(supported: {', '.join(SUPPORTED_SUFFIXES)})"
        )
    if path.stat().st_size == 0:
        raise UserError(f"{path}: empty file")

    parts = _read_parts(path)
    if not parts:
        raise UserError(f"{path}: no triangle faces (empty mesh or a point cloud)")

    vertex_blocks, face_blocks, normal_blocks = [], [], []
    base = 0
    file_normals = all(n is not None for _, _, n in parts)
    for vertices, faces, normals in parts:
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise UserError(f"{path}: faces are not triangles (shape {faces.shape})")
        if not np.isfinite(vertices).all():
            raise UserError(f"{path}: vertex coordinates contain NaN or Inf")
        if faces.min() < 0 or faces.max() >= len(vertices):
            raise UserError(f"{path}: face indices out of range (0..{len(vertices) - 1})")
        if file_normals and not np.isfinite(normals).all():
            file_normals = False
        vertex_blocks.append(vertices)
        face_blocks.append(faces.astype(np.int64) + base)
        normal_blocks.append(normals)
        base += len(vertices)
    vertices = np.concatenate(vertex_blocks)
    faces = np.concatenate(face_blocks)
    normals = np.concatenate(normal_blocks) if file_normals else None

    if normals is None:
        vertices, faces = _weld(vertices, faces)
    # Drop vertices no face uses: they would distort the bounds and attach to nothing useful.
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.reshape(-1)] = True
    if not used.all():
        remap = np.cumsum(used) - 1
        vertices = vertices[used]
        normals = normals[used] if normals is not None else None
        faces = remap[faces]

    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    extent = hi - lo
    longest = float(extent.max())
    magnitude = float(np.abs(vertices).max())
    if longest <= 1e-12 * max(magnitude, 1.0) or not np.isfinite(longest):
        raise UserError(f"{path}: all vertices coincide (the mesh has no size)")
    if float(extent.min()) <= FLAT_RATIO * longest:
        axis = "xyz"[int(np.argmin(extent))]
        raise UserError(f"{path}: flat mesh (zero thickness along {axis}): it has no volume")

    scale = 1.0 / longest
    # normalised = (original - offset) * scale with the bounding box centred on 0.5
    offset = (lo + hi) / 2.0 - 0.5 * longest
    normalised = (vertices - offset) * scale
    np.clip(normalised, 0.0, 1.0, out=normalised)  # rounding only; keeps the contract exact
    faces32 = np.ascontiguousarray(faces, dtype=np.int32)
    unit = (
        area_weighted_normals(normalised, faces32) if normals is None else normalise_rows(normals)
    )
    if normals is not None:  # zero-length normals in the file: use the computed ones there
        zero = np.linalg.norm(normals, axis=1) <= 1e-12
        if zero.any():
            unit[zero] = area_weighted_normals(normalised, faces32)[zero]
    return Mesh(
        vertices=np.ascontiguousarray(normalised),
        faces=faces32,
        normals=np.ascontiguousarray(unit),
        scale=scale,
        offset=offset,
        source=str(path),
        normals_from_file=normals is not None,
    )
