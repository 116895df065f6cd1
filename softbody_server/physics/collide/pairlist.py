"""The candidate pair list with a skin (a Verlet list; the model:
:mod:`softbody_server.physics.collide`).

At a build, every pair of colliding particles closer than ``reach = d + skin`` goes into a
per-particle list (row ``i`` of surface particle ``surf[i]`` holds its partners
``nbr[rs[i]:rs[i] + cnt[i]]``, both sides of a pair, in the grid's traversal order). The list stays
exact while no particle has moved more than ``skin / 2`` since the build: a pair now closer
than d was then closer than d + skin, so it is in the list (Verlet 1967; the body-box
prefilter of :func:`grid.build_grid` is grown by the same reach, so it holds too).
:func:`moved_beyond` checks that bound at every force evaluation; the list is rebuilt only when
it fails. Each list slot keeps its pair's tangential anchor (``act``: the pair was in contact at
the last evaluation, ``ar``: the anchor), written only by the row's particle; a rebuild carries
every anchor over to the new slot of the same pair.
"""

from __future__ import annotations

from numba import njit, prange

from softbody_server.physics.collide.contact import _skip
from softbody_server.physics.collide.slots import G_E, G_LO, G_N


@njit(cache=True, nogil=True)
def moved_beyond(X, surf, Xb, lim2):
    """True when a colliding particle moved more than sqrt(lim2) from ``Xb`` (its position at
    the last build, by surface index) or is not finite."""
    for i in range(surf.shape[0]):
        p = surf[i]
        dx = X[0, p] - Xb[0, i]
        dy = X[1, p] - Xb[1, i]
        dz = X[2, p] - Xb[2, i]
        if not (dx * dx + dy * dy + dz * dz <= lim2):
            return True
    return False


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
    ly = yp - (geo[G_LO + 1] + iy * e)
    lz = zp - (geo[G_LO + 2] + iz * e)
    x0 = max(ix - 1, 0)
    x1 = min(ix + 1, nx - 1)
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
            if ey * ey + ez * ez >= reach2:
                continue  # the whole row is out of reach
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
