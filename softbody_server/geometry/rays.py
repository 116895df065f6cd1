"""Rays against triangles: what a click or a particle's line of sight hits first (picking
through obstacles, issue 10)."""

from __future__ import annotations

import math

import numpy as np

CHUNK = 20_000  # triangles tested at a time (bounds the temporaries: rays x CHUNK x 3)


def first_hits(triangles, origin, directions) -> np.ndarray:
    """``(k,)`` the distance [m] along each unit ray ``origin + t directions[i]`` (t > 0) to
    its first hit of ``triangles (M, 3, 3)``, inf where it misses them all (Moeller & Trumbore
    1997; both faces of a triangle)."""
    d = np.asarray(directions, np.float64).reshape(-1, 3)
    out = np.full(len(d), math.inf)
    tri = np.asarray(triangles, np.float64).reshape(-1, 3, 3)
    o = np.asarray(origin, np.float64)
    for c in range(0, len(tri), CHUNK):
        a = tri[c : c + CHUNK, 0]
        e1 = tri[c : c + CHUNK, 1] - a
        e2 = tri[c : c + CHUNK, 2] - a
        s = o - a  # (M, 3)
        q = np.cross(s, e1)  # (M, 3)
        p = np.cross(d[:, None, :], e2[None])  # (k, M, 3)
        det = np.einsum("mj,kmj->km", e1, p)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            u = np.einsum("mj,kmj->km", s, p) * inv
            w = (d @ q.T) * inv
            t = (e2 * q).sum(axis=1)[None, :] * inv
            hit = (np.abs(det) > 1e-12) & (u >= 0) & (w >= 0) & (u + w <= 1) & (t > 0)
        if hit.any():
            out = np.minimum(out, np.where(hit, t, math.inf).min(axis=1))
    return out


def first_hit(vertices, faces, origin, direction) -> float:
    """[m] along one ray (``direction`` need not be unit) to its first hit of the triangles
    ``vertices (N, 3)``, ``faces (M, 3)``; inf when it misses them."""
    d = np.asarray(direction, np.float64)
    norm = np.linalg.norm(d)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if len(f) == 0 or not (np.isfinite(norm) and norm > 0):
        return math.inf
    return float(first_hits(np.asarray(vertices, np.float64)[f], origin, d / norm)[0])


def hidden(corners, *, eye, points, owner=None, offsets=None) -> np.ndarray:
    """``(k,) bool``: an obstacle triangle lies on the line of sight from ``eye`` to each of
    ``points (k, 3)`` (the point is behind it). ``corners (3M, 3)``: the triangles' corners,
    each moved by ``offsets[owner[i]]`` (its obstacle's displacement) when given."""
    rel = np.asarray(points, np.float64).reshape(-1, 3) - np.asarray(eye, np.float64)
    dist = np.linalg.norm(rel, axis=1)
    triangles = np.asarray(corners, np.float64).reshape(-1, 3)
    if not len(rel) or not len(triangles):
        return np.zeros(len(rel), bool)
    if offsets is not None and owner is not None and len(owner) and len(offsets) > np.max(owner):
        triangles = triangles + np.asarray(offsets, np.float64)[np.asarray(owner)]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = first_hits(triangles, eye, rel / dist[:, None])
    return t < dist
