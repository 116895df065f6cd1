"""The skinned browser mesh's chunks: each palette part split on a coarse spatial grid.

Each palette colour part (:mod:`.palette`) spans the whole body, so a key frame that re-sends
the parts re-sends the whole mesh (424 KB for the default bunny) even when only the cells under
a click left the tolerance (a click's first frame: 414 of 17,076 vertices). Here every part is
split on a ``grid x grid x grid`` grid of the mesh's rest bounding box: a face goes to the grid
cell of its rest centroid, and each (part, grid cell) with faces is one *chunk*, one viser
skinned mesh that :mod:`.skinned` keys (re-sends) on its own. A vertex used by faces of
several chunks has one *row* in each (the same skinning: points and weights); a point of the
embedding used by a chunk is one *slot* (a bone of that chunk's mesh).

:class:`ChunkLayout` holds the rows and slots of all chunks concatenated chunk after chunk and
the sparse ``(rows, slots)`` skinning matrix, so a frame's work is a few numpy passes and
sparse products over all chunks at once, not a Python loop over them.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import scipy.sparse

#: Cells per side of the grid that splits each palette part, at most. The default bunny's click
#: (the first frame of the default push, wire bytes; ``scripts/bench_stream.py``): 353 KB
#: unsplit, 121 KB at 2 (96 chunks), 101 KB at 3 (243), 114 KB at 4 (430); a frame that
#: re-sends every chunk (a wobbling body) costs the streamer a message per chunk: at 3 it took
#: ~35 % more CPU than the unsplit parts, at 2 about the same.
CHUNK_GRID = int(os.environ.get("SOFTBODY_CHUNK_GRID", "2"))  # the variable: benchmarks
#: ... and a grid cell holds about this many mesh vertices at least (a small mesh is split
#: less: its chunks would be a few faces each).
CHUNK_VERTICES = 600


def chunk_grid(vertex_count: int, grid: int | None = None) -> int:
    """The grid for a mesh of ``vertex_count`` vertices: at most ``grid`` (default
    :data:`CHUNK_GRID`) cells per side, fewer so that a cell holds about
    :data:`CHUNK_VERTICES` vertices (1 for 600 or fewer)."""
    most = CHUNK_GRID if grid is None else int(grid)
    fit = round((max(vertex_count, 1) / CHUNK_VERTICES) ** (1 / 3))
    return int(np.clip(fit, 1, max(most, 1)))


@dataclasses.dataclass
class ChunkLayout:
    """The chunks' rows and slots (see the module docstring).

    Attributes:
        part: ``(C,)`` the palette part of each chunk.
        faces: per chunk, ``(f, 3) uint32`` faces in chunk-local row ids.
        row_start: ``(C + 1,)`` chunk ``c``'s rows are ``row_start[c]:row_start[c + 1]``.
        row_vertex: ``(R,)`` the mesh vertex of each row; ``row_chunk`` its chunk.
        row_slots: ``(R, 4)`` the slots (global ids) of each row's 4 weights.
        slot_start: ``(C + 1,)`` chunk ``c``'s slots are ``slot_start[c]:slot_start[c + 1]``.
        slot_point: ``(S,)`` the embedding point of each slot; ``slot_chunk`` its chunk.
        skin: ``(R, S)`` sparse: row ``r`` is ``sum_s skin[r, s] bone_s``.
        vertex_row: ``(U,)`` a row of each mesh vertex used by a chunk.
        vertex_skin: ``(U, Q)`` sparse: that vertex is ``sum_q skin[u, q] point_q`` (while every
            copy of a point is alike, :mod:`.skinned` works on these: fewer).
        twins: ``(D, 2)`` pairs of rows that are copies of one vertex (in two chunks).
    """

    part: np.ndarray
    faces: list[np.ndarray]
    row_start: np.ndarray
    row_vertex: np.ndarray
    row_chunk: np.ndarray
    row_slots: np.ndarray
    slot_start: np.ndarray
    slot_point: np.ndarray
    slot_chunk: np.ndarray
    skin: scipy.sparse.csr_matrix
    twins: np.ndarray
    vertex_row: np.ndarray
    vertex_skin: scipy.sparse.csr_matrix

    def __len__(self) -> int:
        return len(self.part)

    def rows(self, c: int) -> slice:
        return slice(int(self.row_start[c]), int(self.row_start[c + 1]))

    def slots(self, c: int) -> slice:
        return slice(int(self.slot_start[c]), int(self.slot_start[c + 1]))


def grid_cells(points: np.ndarray, lo: np.ndarray, hi: np.ndarray, grid: int) -> np.ndarray:
    """``(N,) int64``: the cell of a ``grid^3`` grid of the box ``lo..hi`` holding each point."""
    span = np.maximum(hi - lo, 1e-12)
    ijk = np.clip(((points - lo) / span * grid).astype(np.int64), 0, grid - 1)
    return (ijk[:, 2] * grid + ijk[:, 1]) * grid + ijk[:, 0]


def split_chunks(part_ids: list[np.ndarray], part_faces: list[np.ndarray],
                 rest_vertices: np.ndarray, points: np.ndarray, weights: np.ndarray,
                 point_count: int, grid: int | None = None) -> ChunkLayout:  # fmt: skip
    """The chunks of the palette parts (``part_ids``: each part's mesh vertex ids;
    ``part_faces``: its faces in part-local ids) on a grid of ``rest_vertices``'s box
    (:func:`chunk_grid`); ``points``, ``weights``: ``(V, 4)`` each mesh vertex's embedding
    points and weights (of ``point_count`` points)."""
    rest = np.asarray(rest_vertices, np.float64)
    points = np.asarray(points, np.int64)
    grid = chunk_grid(len(rest), grid)
    lo, hi = rest.min(axis=0), rest.max(axis=0)
    parts, faces_out, vertex_rows, slot_points, row_slots = [], [], [], [], []
    for p, (ids, faces) in enumerate(zip(part_ids, part_faces, strict=True)):
        ids = np.asarray(ids, np.int64)
        faces = np.asarray(faces, np.int64).reshape(-1, 3)
        cell = grid_cells(rest[ids[faces]].mean(axis=1), lo, hi, grid)
        for c in np.unique(cell):
            used, inverse = np.unique(ids[faces[cell == c]], return_inverse=True)
            bones = np.unique(points[used])
            parts.append(p)
            faces_out.append(inverse.reshape(-1, 3).astype(np.uint32))
            vertex_rows.append(used)
            slot_points.append(bones)
            row_slots.append(np.searchsorted(bones, points[used]))
    row_start = np.concatenate([[0], np.cumsum([len(v) for v in vertex_rows])]).astype(np.int64)
    slot_start = np.concatenate([[0], np.cumsum([len(b) for b in slot_points])]).astype(np.int64)
    n = len(parts)
    row_vertex = np.concatenate(vertex_rows) if n else np.zeros(0, np.int64)
    slots = (np.concatenate([s + slot_start[c] for c, s in enumerate(row_slots)])
             if n else np.zeros((0, 4), np.int64))  # fmt: skip
    row_chunk = np.repeat(np.arange(n), np.diff(row_start))
    used, vertex_row = np.unique(row_vertex, return_index=True)  # a copy of each vertex
    w = np.asarray(weights, np.float64)[row_vertex]
    skin = scipy.sparse.csr_matrix(
        (w.ravel(), slots.ravel(), np.arange(0, 4 * len(slots) + 1, 4)),
        shape=(len(slots), int(slot_start[-1])),
    )
    return ChunkLayout(
        part=np.asarray(parts, np.int64),
        faces=faces_out,
        row_start=row_start,
        row_vertex=row_vertex,
        row_chunk=row_chunk,
        row_slots=slots,
        slot_start=slot_start,
        slot_point=np.concatenate(slot_points) if n else np.zeros(0, np.int64),
        slot_chunk=np.repeat(np.arange(n), np.diff(slot_start)),
        skin=skin,
        twins=_twins(row_vertex, row_chunk),
        vertex_row=vertex_row,
        vertex_skin=scipy.sparse.csr_matrix(
            (
                np.asarray(weights, np.float64)[used].ravel(),
                points[used].ravel(),
                np.arange(0, 4 * len(used) + 1, 4),
            ),
            shape=(len(used), int(point_count)),
        ),  # fmt: skip
    )


def _twins(row_vertex: np.ndarray, row_chunk: np.ndarray) -> np.ndarray:
    """``(D, 2)``: each row paired with the next copy of its vertex in another chunk (a vertex
    in ``k`` chunks gives ``k - 1`` pairs, a chain)."""
    order = np.lexsort((row_chunk, row_vertex))
    same = row_vertex[order[1:]] == row_vertex[order[:-1]]
    return np.stack([order[:-1][same], order[1:][same]], axis=1).astype(np.int64)


def chunk_max(values: np.ndarray, row_start: np.ndarray) -> np.ndarray:
    """``(C,)``: the largest of per-row ``values`` in each chunk, chunk ``c``'s rows being
    ``row_start[c]:row_start[c + 1]`` (``-inf`` for a chunk without rows)."""
    out = np.full(len(row_start) - 1, -np.inf)
    full = np.flatnonzero(np.diff(row_start) > 0)
    if len(values) and len(full):
        out[full] = np.maximum.reduceat(values, row_start[full])
    return out


def norm2(a: np.ndarray) -> np.ndarray:
    """``(N,)``: the squared length of each row of ``a`` ``(N, 3)``."""
    return np.einsum("rd,rd->r", a, a)


def choose_bones(lay: ChunkLayout, anchor, sent, target, local, steps):
    """``(bones (S, 3), shown (R, 3), keyed (C,))``: per chunk, the coarsest of ``steps``
    (distances, coarsest first; else every moved bone) whose bones show the chunk within the
    tolerance (``steps[0]``) of ``local`` (the full mesh's rows), where a row shows
    ``anchor + skin @ bones``: the bones that moved more than the step from ``sent`` towards
    ``target``, those bones and the rows they show; ``keyed``: the chunks that no step shows
    within the tolerance."""
    moves = norm2(target - sent)
    tol2 = steps[0] ** 2
    bones, shown = target.copy(), anchor + lay.skin @ target  # every moved bone
    open_ = chunk_max(norm2(shown - local), lay.row_start) <= tol2
    keyed = ~open_
    for step in steps:
        if not open_.any():
            break
        moved = (moves > step**2) & open_[lay.slot_chunk]
        trial_bones = np.where(moved[:, None], target, sent)
        trial = anchor + lay.skin @ trial_bones
        ok = open_ & (chunk_max(norm2(trial - local), lay.row_start) <= tol2)
        rows, slots = ok[lay.row_chunk], ok[lay.slot_chunk]
        shown[rows], bones[slots] = trial[rows], trial_bones[slots]
        open_ &= ~ok
    return bones, shown, keyed


def seam_chunks(lay: ChunkLayout, keyed, shown, local, seam: float) -> np.ndarray:
    """``(C,)``: the chunks not ``keyed`` to key as well so that no two copies of a vertex are
    more than ``seam`` apart (a keyed chunk shows ``local``, the full mesh's rows; the others
    ``shown``), repeated until none is."""
    a, b = lay.twins[:, 0], lay.twins[:, 1]
    ca, cb = lay.row_chunk[a], lay.row_chunk[b]
    sa, sb, la, lb = shown[a], shown[b], local[a], local[b]
    out = np.zeros(len(lay), bool)
    now = np.asarray(keyed, bool).copy()
    while True:
        ka, kb = now[ca], now[cb]
        gap = np.where(ka[:, None], la, sa) - np.where(kb[:, None], lb, sb)
        apart = norm2(gap) > seam**2
        more = np.zeros(len(lay), bool)
        more[ca[apart]] = more[cb[apart]] = True
        more &= ~now
        if not more.any():
            return out
        out |= more
        now |= more
