"""The broad phase: a counting sort of the colliding particles into a dense grid
(the model: :mod:`softbody_server.physics.collide`)."""

from __future__ import annotations

import numpy as np
from numba import njit

from softbody_server.physics.collide.slots import G_E, G_LO, G_N


@njit(inline="always")
def _body_boxes(X, surf, body, boxes, near, d):
    """Each body's bounding box (``boxes (B, 6)``: lower corner, upper corner) over its
    colliding particles, and ``near[b, c]``: b != c and their boxes grown by d meet."""
    B = boxes.shape[0]
    for b in range(B):
        for a in range(3):
            boxes[b, a] = np.inf
            boxes[b, 3 + a] = -np.inf
    for i in range(surf.shape[0]):
        p = surf[i]
        b = body[p]
        for a in range(3):
            boxes[b, a] = min(boxes[b, a], X[a, p])
            boxes[b, 3 + a] = max(boxes[b, 3 + a], X[a, p])
    for b in range(B):
        for c in range(B):
            ok = b != c
            for a in range(3):
                ok = (
                    ok and boxes[b, a] - d <= boxes[c, 3 + a] and boxes[c, a] <= boxes[b, 3 + a] + d
                )
            near[b, c] = ok


@njit(inline="always")
def _in_grid(p, x, y, z, body, boxes, near, d):
    """True when particle p at (x, y, z) lies in a near body's box grown by d."""
    bp = body[p]
    for b in range(boxes.shape[0]):
        if near[bp, b] and (boxes[b, 0] - d <= x <= boxes[b, 3] + d
                            and boxes[b, 1] - d <= y <= boxes[b, 4] + d
                            and boxes[b, 2] - d <= z <= boxes[b, 5] + d):  # fmt: skip
            return True
    return False


@njit(inline="always")
def _mark(X, surf, body, boxes, near, selfc, d, cid):
    """``cid[p] = 0`` for the particles that collide now (-1 for the others in ``surf``);
    returns their count and bounding box (lo0, lo1, lo2, hi0, hi1, hi2)."""
    lo0 = lo1 = lo2 = np.inf
    hi0 = hi1 = hi2 = -np.inf
    n_in = 0
    for i in range(surf.shape[0]):
        p = surf[i]
        x = X[0, p]
        y = X[1, p]
        z = X[2, p]
        cid[p] = -1
        if not (abs(x) < 1e12 and abs(y) < 1e12 and abs(z) < 1e12):
            continue
        if not selfc:
            if not _in_grid(p, x, y, z, body, boxes, near, d):
                continue
        cid[p] = 0
        n_in += 1
        lo0 = min(lo0, x)
        lo1 = min(lo1, y)
        lo2 = min(lo2, z)
        hi0 = max(hi0, x)
        hi1 = max(hi1, y)
        hi2 = max(hi2, z)
    return n_in, lo0, lo1, lo2, hi0, hi1, hi2


@njit(inline="always")
def _sort(X, surf, body, geo, cid, start, cursor, order, sX, sB):
    """The counting sort into the grid ``geo`` describes: ``cid``, ``start``, ``order``, ``sX``,
    ``sB`` (``cursor`` scratch) for the particles marked ``cid >= 0``."""
    lo0 = geo[G_LO]
    lo1 = geo[G_LO + 1]
    lo2 = geo[G_LO + 2]
    e = geo[G_E]
    nx = int(geo[G_N])
    ny = int(geo[G_N + 1])
    nz = int(geo[G_N + 2])
    C = nx * ny * nz
    inv = 1.0 / e
    for c in range(C + 1):
        start[c] = 0
    for i in range(surf.shape[0]):
        p = surf[i]
        if cid[p] < 0:
            continue
        ix = min(int((X[0, p] - lo0) * inv), nx - 1)
        iy = min(int((X[1, p] - lo1) * inv), ny - 1)
        iz = min(int((X[2, p] - lo2) * inv), nz - 1)
        c = ix + nx * (iy + ny * iz)
        cid[p] = c
        start[c + 1] += 1
    for c in range(C):
        start[c + 1] += start[c]
    for c in range(C):
        cursor[c] = start[c]
    for i in range(surf.shape[0]):
        p = surf[i]
        c = cid[p]
        if c >= 0:
            k = cursor[c]
            order[k] = p
            sX[0, k] = X[0, p]
            sX[1, k] = X[1, p]
            sX[2, k] = X[2, p]
            sB[k] = body[p]
            cursor[c] = k + 1


@njit(cache=True, nogil=True)
def build_grid(X, surf, body, boxes, near, selfc, d, capacity, geo, cid, start, cursor, order,
               sX, sB):  # fmt: skip
    """Counting sort of the colliding particles into a dense grid over their bounding box.

    ``surf`` lists the particles that may collide (the surface). One collides now when it is
    finite and (without self contacts) inside another body's bounding box grown by ``d``
    (``boxes (B, 6)`` scratch), tested only against the bodies whose grown box meets its own
    body's (``near (B, B)`` scratch, from the bodies' boxes). The box test is symmetric:
    a particle within d of another body's particle lies in that body's grown box, so both of a
    pair are in the grid or neither is. Cells have edge ``e >= d`` (``e = d`` unless the box
    would need more than ``capacity`` cells), numbered x fastest: cell ``c`` holds
    ``order[start[c]:start[c + 1]]``, and the three cells of a row around a particle are one
    contiguous range. ``cid[p]`` is p's cell, -1 when it does not collide (set for ``surf``
    only: the others stay -1); ``geo`` the grid's corner, edge and shape; ``sX`` the positions
    and ``sB`` the bodies in sorted order. Returns the number of particles in the grid
    (``order[:n]``)."""
    if not selfc:
        _body_boxes(X, surf, body, boxes, near, d)
    n_in, lo0, lo1, lo2, hi0, hi1, hi2 = _mark(X, surf, body, boxes, near, selfc, d, cid)
    if n_in == 0:
        geo[G_E] = d
        geo[G_N] = geo[G_N + 1] = geo[G_N + 2] = 1
        start[0] = start[1] = 0
        return 0
    e = d
    while ((hi0 - lo0) / e + 1.0) * ((hi1 - lo1) / e + 1.0) * ((hi2 - lo2) / e + 1.0) > capacity:
        e *= 1.25  # coarser cells: still >= d, so the 27 around a particle hold all partners
    nx = int((hi0 - lo0) / e) + 1
    ny = int((hi1 - lo1) / e) + 1
    nz = int((hi2 - lo2) / e) + 1
    geo[G_LO] = lo0
    geo[G_LO + 1] = lo1
    geo[G_LO + 2] = lo2
    geo[G_E] = e
    geo[G_N] = nx
    geo[G_N + 1] = ny
    geo[G_N + 2] = nz
    _sort(X, surf, body, geo, cid, start, cursor, order, sX, sB)
    return n_in
