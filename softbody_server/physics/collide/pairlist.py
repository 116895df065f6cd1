"""The candidate pair list with a skin (a Verlet list; the model:
:mod:`softbody_server.physics.collide`).

At a build, every pair of colliding particles closer than ``reach = d + skin`` goes into a
per-particle list (row ``i`` of surface particle ``surf[i]`` holds its partners
``nbr[rs[i]:rs[i] + cnt[i]]``, both sides of a pair, in the grid's traversal order). The list stays
exact while no pair of particles has moved relative to each other by more than the skin since
the build: a pair now closer than d was then closer than d + skin, so it is in the list (Verlet
1967; the body-box prefilter of :func:`grid.build_grid` is grown by the same reach, so it holds
too). :func:`moved_beyond` bounds the relative displacement per pair of bodies at every force
evaluation (a body's own motion cancels: blocks falling side by side keep their list;
:func:`allowance` lets bodies that were far apart move by their gap less d); the list is
rebuilt only when the bound fails. Each list slot keeps its pair's tangential anchor (``act``:
the pair was in contact at the last evaluation, ``ar``: the anchor), written only by the row's
particle; a rebuild carries every anchor over to the new slot of the same pair.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from softbody_server.physics.collide.contact import _skip
from softbody_server.physics.collide.grid import _body_boxes
from softbody_server.physics.collide.slots import G_E, G_LO, G_N, HALF_SKIN_MARGIN


@njit(cache=True, nogil=True)
def moved_beyond(X, surf, body_rows, Xb, dbox, allow, selfc, half2):
    """True when the list may miss a contact at X: some pair of bodies (A, B) moved relative to
    each other by more than ``allow[A, B]`` since the build (``Xb``: the positions then, by
    surface index; body b's rows ``body_rows[b]:body_rows[b + 1]``), or a colliding particle is
    not finite. Each body's displacements since the
    build lie in a ball around the centre c of their box (``dbox (B, 6)`` scratch) of radius m
    (the largest distance from c), so a pair's relative displacement is at most
    ``m_A + m_B + |c_A - c_B|`` (bodies falling together move little relative to each other:
    the list is kept). A body with itself (A = B) counts only with self contacts (``selfc``).
    Checked first: whether every particle moved at most ``sqrt(half2)``, half the skin (that
    holds the bound as well, in one pass)."""
    for i in range(surf.shape[0]):  # first the plain bound: no particle moved half the skin
        p = surf[i]
        u0 = X[0, p] - Xb[0, i]
        u1 = X[1, p] - Xb[1, i]
        u2 = X[2, p] - Xb[2, i]
        if not (u0 * u0 + u1 * u1 + u2 * u2 <= half2):
            break
    else:
        return False  # (bodies at rest: one pass)
    B = dbox.shape[0]
    for b in range(B):  # body b's rows in registers (particles are numbered body by body)
        lo0 = lo1 = lo2 = np.inf
        hi0 = hi1 = hi2 = -np.inf
        for i in range(body_rows[b], body_rows[b + 1]):
            p = surf[i]
            u0 = X[0, p] - Xb[0, i]
            u1 = X[1, p] - Xb[1, i]
            u2 = X[2, p] - Xb[2, i]
            if not (abs(u0) + abs(u1) + abs(u2) < 1e12):
                return True  # not finite
            lo0 = min(lo0, u0)
            lo1 = min(lo1, u1)
            lo2 = min(lo2, u2)
            hi0 = max(hi0, u0)
            hi1 = max(hi1, u1)
            hi2 = max(hi2, u2)
        dbox[b, 0] = lo0
        dbox[b, 1] = lo1
        dbox[b, 2] = lo2
        dbox[b, 3] = hi0
        dbox[b, 4] = hi1
        dbox[b, 5] = hi2
    for b in range(B):  # in place: the centre (0:3); its largest distance (3; -1: no rows)
        for a in range(3):
            dbox[b, a] = 0.5 * (dbox[b, a] + dbox[b, 3 + a])
        m2 = -1.0
        for i in range(body_rows[b], body_rows[b + 1]):
            p = surf[i]
            u0 = X[0, p] - Xb[0, i] - dbox[b, 0]
            u1 = X[1, p] - Xb[1, i] - dbox[b, 1]
            u2 = X[2, p] - Xb[2, i] - dbox[b, 2]
            m2 = max(m2, u0 * u0 + u1 * u1 + u2 * u2)
        dbox[b, 3] = math.sqrt(m2) if m2 >= 0.0 else -1.0
    for b in range(B):
        if dbox[b, 3] < 0.0:
            continue
        for c in range(b if selfc else b + 1, B):
            if dbox[c, 3] < 0.0:
                continue
            dc = math.sqrt((dbox[b, 0] - dbox[c, 0]) ** 2 + (dbox[b, 1] - dbox[c, 1]) ** 2
                           + (dbox[b, 2] - dbox[c, 2]) ** 2)  # fmt: skip
            if not (dbox[b, 3] + dbox[c, 3] + dc <= allow[b, c]):
                return True
    return False


@njit(cache=True, nogil=True)
def allowance(X, surf, body, dbox, near, distance, skin, allow):
    """``allow[A, B]``, the relative displacement of bodies A and B that keeps a list built at X
    exact: the skin (a pair now closer than d was closer than d + skin, so it is listed), or,
    for bodies whose colliding particles' boxes are g > d + skin apart, g - d (no pair of them
    can have come within d). Both times ``HALF_SKIN_MARGIN`` (rounding). ``dbox (B, 6)``,
    ``near (B, B)``: scratch."""
    B = dbox.shape[0]
    _body_boxes(X, surf, body, dbox, near, 0.0)
    for b in range(B):
        for c in range(B):
            g2 = 0.0
            for a in range(3):
                g = max(dbox[b, a] - dbox[c, 3 + a], dbox[c, a] - dbox[b, 3 + a], 0.0)
                g2 += g * g
            g = math.sqrt(g2) if (b != c and abs(g2) < 1e300) else 0.0
            allow[b, c] = max(skin, g - distance) * HALF_SKIN_MARGIN


@njit(inline="always")
def _row(p, fill, X, body, grid, geo, cid, start, order, sX, sB, reach2, bodies, selfc, base,
         nbr):  # fmt: skip
    """Partners of p closer than sqrt(reach2) in the grid's traversal order (``fill``: written
    to ``nbr[base:]``, which has room for the bound), or (not ``fill``) the particles in the
    rows within reach: an upper bound on their number."""
    e = geo[G_E]
    nx = int(geo[G_N])
    ny = int(geo[G_N + 1])
    nz = int(geo[G_N + 2])
    c = cid[p]
    bp = body[p]
    xp = X[0, p]
    yp = X[1, p]
    zp = X[2, p]
    ix = c % nx
    iy = (c // nx) % ny
    iz = c // (nx * ny)
    lx = xp - (geo[G_LO] + ix * e)
    ly = yp - (geo[G_LO + 1] + iy * e)
    lz = zp - (geo[G_LO + 2] + iz * e)
    xm = max(ix - 1, 0)
    xp1 = min(ix + 1, nx - 1)
    ex = e - lx
    n = 0
    for dz in range(-1, 2):
        jz = iz + dz
        if jz < 0 or jz >= nz:
            continue
        ez = lz if dz < 0 else (e - lz if dz > 0 else 0.0)
        for dy in range(-1, 2):
            jy = iy + dy
            if jy < 0 or jy >= ny:
                continue
            ey = ly if dy < 0 else (e - ly if dy > 0 else 0.0)
            w2 = reach2 - ey * ey - ez * ez
            if w2 <= 0.0:
                continue  # the whole row is out of reach
            # the row's cells within reach along x (in the row: |x - xp| < sqrt(w2))
            x0 = xm if lx * lx < w2 else ix
            x1 = xp1 if ex * ex < w2 else ix
            row = nx * (jy + ny * jz)
            if not fill:
                n += start[row + x1 + 1] - start[row + x0]
                continue
            if not selfc:
                # other bodies only: branch-free (a mispredicted branch per particle scanned
                # cost more than the test), each slot written and kept when it is a pair
                for s in range(start[row + x0], start[row + x1 + 1]):
                    rx = xp - sX[0, s]
                    ry = yp - sX[1, s]
                    rz = zp - sX[2, s]
                    ok = (sB[s] != bp) & (rx * rx + ry * ry + rz * rz < reach2) & bodies
                    nbr[base + n] = order[s]
                    n += ok
                continue
            for s in range(start[row + x0], start[row + x1 + 1]):
                rx = xp - sX[0, s]
                ry = yp - sX[1, s]
                rz = zp - sX[2, s]
                r2 = rx * rx + ry * ry + rz * rz
                if r2 >= reach2:
                    continue
                q = order[s]
                if q == p or _skip(p, q, body, grid, bodies, selfc):
                    continue
                nbr[base + n] = q
                n += 1
    return n


@njit(cache=True, nogil=True, parallel=True)
def build_list(n_in, X, surf, arow, body, grid, geo, cid, start, order, sX, sB, reach, bodies,
               selfc, rs, cnt, nbr, act, ar, ors, ocnt, onbr, oact, oar, Xb):  # fmt: skip
    """The pair list of the ``n_in`` particles in the (built) grid: row i's partners in
    ``nbr[rs[i]:rs[i] + cnt[i]]`` (filled from row starts of an upper bound, the particles in
    the grid rows within reach: one pass over the pairs; then compacted), with the anchors
    ``act, ar`` carried over from the previous list ``ors, ocnt, onbr, oact, oar`` (same rows),
    and ``Xb`` the build positions.
    Returns the slots used, or minus the slots the bound needs when ``nbr`` is too short
    (nothing written then but ``rs``)."""
    R = surf.shape[0]
    reach2 = reach * reach
    for i in prange(R):
        rs[i + 1] = 0
        cnt[i] = 0
    for s in prange(n_in):
        p = order[s]
        rs[arow[p] + 1] = _row(p, False, X, body, grid, geo, cid, start, order, sX, sB, reach2,
                               bodies, selfc, 0, nbr)  # fmt: skip
    rs[0] = 0
    for i in range(R):
        rs[i + 1] += rs[i]
    if rs[R] > nbr.shape[0]:
        return -rs[R]
    for s in prange(n_in):
        p = order[s]
        i = arow[p]
        cnt[i] = _row(p, True, X, body, grid, geo, cid, start, order, sX, sB, reach2, bodies,
                      selfc, rs[i], nbr)  # fmt: skip
        # carry the anchors over: both rows list the partners in about the same (traversal)
        # order, so the search resumes after the last match
        j0 = ors[i]
        m = ocnt[i]
        j = 0
        for k in range(rs[i], rs[i] + cnt[i]):
            q = nbr[k]
            act[k] = 0
            for _ in range(m):
                jj = j0 + j
                j = j + 1 if j + 1 < m else 0
                if onbr[jj] == q:
                    if oact[jj]:
                        act[k] = 1
                        ar[k, 0] = oar[jj, 0]
                        ar[k, 1] = oar[jj, 1]
                        ar[k, 2] = oar[jj, 2]
                    break
    # compact the rows (in place, left to right: a row only moves down): the gather then
    # streams through a few contiguous slots instead of one cache line per row
    used = 0
    for i in range(R):
        b = rs[i]
        rs[i] = used
        for k in range(cnt[i]):
            nbr[used + k] = nbr[b + k]
            act[used + k] = act[b + k]
            ar[used + k, 0] = ar[b + k, 0]
            ar[used + k, 1] = ar[b + k, 1]
            ar[used + k, 2] = ar[b + k, 2]
        used += cnt[i]
    rs[R] = used
    for i in prange(R):
        p = surf[i]
        Xb[0, i] = X[0, p]
        Xb[1, i] = X[1, p]
        Xb[2, i] = X[2, p]
    return used
