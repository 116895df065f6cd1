"""Texture colours for the browser mesh: a palette, and the mesh split into one part per colour.

viser 1.1's plain mesh node (``add_mesh_simple``) has one colour and recomputes normals on the
client; a GLB (``add_mesh_trimesh``) has vertex colours but must be re-sent whole on every change.
The colours never change during a simulation (each vertex samples the volume texture at its
*undeformed* position), so the mesh is split once into :data:`PALETTE_SIZE` plain mesh nodes, one
per palette colour (k-means over the faces' sampled colours); each frame only the vertex
positions of each part are sent (12 bytes per vertex, plus the few vertices shared by two parts).
Faces are therefore flat per-face colours from a palette, not per-vertex gradients.
"""

from __future__ import annotations

import dataclasses

import numpy as np

PALETTE_SIZE = 12


@dataclasses.dataclass
class PaletteMesh:
    """A mesh split into one part per palette colour (see the module docstring).

    Attributes:
        palette: ``(K, 3) uint8`` part colours.
        vertex_ids: per part, the ``(n_k,) int64`` global vertex ids it uses.
        faces: per part, ``(f_k, 3) int32`` faces in part-local vertex ids.
    """

    palette: np.ndarray
    vertex_ids: list[np.ndarray]
    faces: list[np.ndarray]

    @property
    def sent_vertices(self) -> int:
        return int(sum(len(v) for v in self.vertex_ids))


def make_palette(
    vertex_colours: np.ndarray, faces: np.ndarray, k: int = PALETTE_SIZE
) -> np.ndarray:
    """``k`` representative colours ``(k', 3) uint8`` of the faces (a few k-means iterations)."""
    face_colours = vertex_colours[faces].astype(np.float32).mean(axis=1)
    unique = np.unique(np.rint(face_colours).astype(np.uint8), axis=0)
    if len(unique) <= k:
        return unique
    rng = np.random.default_rng(0)
    centres = unique[rng.choice(len(unique), k, replace=False)].astype(np.float32)
    sample = face_colours[rng.choice(len(face_colours), min(len(face_colours), 20000), False)]
    for _ in range(12):
        label = _nearest(sample, centres)
        for c in range(k):
            members = sample[label == c]
            if len(members):
                centres[c] = members.mean(axis=0)
    return np.clip(np.rint(centres), 0, 255).astype(np.uint8)


def _nearest(colours: np.ndarray, palette: np.ndarray) -> np.ndarray:
    d = ((colours[:, None, :] - palette[None, :, :].astype(np.float32)) ** 2).sum(axis=2)
    return np.argmin(d, axis=1)


def split_by_palette(
    vertex_colours: np.ndarray, faces: np.ndarray, palette: np.ndarray, *, smoothing: int = 2
) -> PaletteMesh:
    """Label faces with palette colours and build the per-colour parts.

    Every vertex takes its nearest palette colour; a face takes the label two of its vertices
    agree on (else its first vertex's); ``smoothing`` rounds of "a vertex takes the most common
    label of its faces" then straighten ragged borders. Border vertices are sent once per part
    that uses them, so fewer, smoother regions mean fewer bytes per frame.
    """
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    if len(faces) == 0:
        return PaletteMesh(palette=palette[:0], vertex_ids=[], faces=[])
    vertex_label = _nearest(vertex_colours.astype(np.float32), palette)
    label = _vote(vertex_label, faces)
    k = len(palette)
    for _ in range(smoothing):
        counts = np.zeros((len(vertex_colours), k), np.int32)
        for corner in range(3):
            np.add.at(counts, (faces[:, corner], label), 1)
        label = _vote(counts.argmax(axis=1), faces)
    ids, local, keep = [], [], []
    for c in range(k):
        f = faces[label == c]
        if len(f) == 0:
            continue
        used, inverse = np.unique(f, return_inverse=True)
        ids.append(used)
        local.append(inverse.reshape(-1, 3).astype(np.int32))
        keep.append(c)
    return PaletteMesh(palette=palette[keep], vertex_ids=ids, faces=local)


def _vote(vertex_label: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = (vertex_label[faces[:, i]] for i in range(3))
    return np.where(b == c, b, a)


def part_style(colour: np.ndarray, opacity: float) -> dict:
    """The viser mesh options of one palette part of the body mesh (plain or skinned): its
    palette colour, the view's opacity, smooth shading, no shadows."""
    return {
        "color": tuple(int(c) for c in colour),
        "opacity": opacity,
        "flat_shading": False,
        "cast_shadow": False,
        "receive_shadow": False,
    }
