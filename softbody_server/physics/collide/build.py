"""The pair list's build: each pair found once, from one side of a half stencil over the grid's
sorted particles (the model: :mod:`softbody_server.physics.collide`; the list:
:mod:`.pairlist`).

The grid (:func:`.grid.build_grid`) sorts the colliding particles by cell, numbered x fastest,
so the cells of one x row are one contiguous range of the sorted order. Sorted particle s meets
every sorted particle t > s within reach in five ranges: the rest of its own row's range (its
cell and the next along x) and the full three-cell ranges of the rows (dy, dz) = (1, 0),
(-1, 1), (0, 1), (1, 1); the other four rows hold only t < s, which meet s from their side. The
rows and the cells along x out of reach of s are skipped, as in a full stencil. A pass over s
lists the pairs (s, t) in that order (about half the candidates of a full stencil, each found
once); a second pass writes each pair into both rows. The pair's *owner* is the row of the
lower row number (particle index); a row lists first the partners whose pairs it does not own
(its *twin* slots), then those it owns, each group in the order the pairs were listed (by the
sorted position of their first particle). The owner slot of a pair knows its twin, the
partner's slot of the same pair (``tw``), and each row where its owner slots begin (``own0``):
the force kernel evaluates a pair once, at its owner slot
(:func:`.contact.contact_forces_parallel`); on one thread, in one pass over the rows in order
(:func:`.contact.contact_forces_rows`), a row's twin slots are complete when it comes (their
owners are lower rows), so it adds them at once.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from softbody_server.physics.collide.slots import G_E, G_LO, G_N


@njit(cache=True, nogil=True)
def list_pairs(n_in, X, body, grid, geo, cid, start, order, sX, sB, reach, bodies, selfc, PA):
    """Pass 1: every pair within ``reach`` of the ``n_in`` particles in the (built) grid, once,
    as sorted positions ``(PA[0, m], PA[1, m])``, s < t, in the order of s. Returns the number
    of pairs (at least as many as ``PA`` has columns: it was too short).

    One loop nest, no inline helper taking arrays: numba increments and decrements the
    reference count of each array passed to an inlined helper at every call (an atomic
    operation each: about 125 ns per particle with a helper)."""
    reach2 = reach * reach
    cap = PA.shape[1] - 1  # the last column: where candidates past the end are written
    e = geo[G_E]
    nx = int(geo[G_N])
    ny = int(geo[G_N + 1])
    nz = int(geo[G_N + 2])
    m = 0
    for s in range(n_in):
        p = order[s]
        c = cid[p]
        bp = sB[s]
        xp = sX[0, s]
        yp = sX[1, s]
        zp = sX[2, s]
        ix = c % nx
        iy = (c // nx) % ny
        iz = c // (nx * ny)
        lx = xp - (geo[G_LO] + ix * e)
        ly = yp - (geo[G_LO + 1] + iy * e)
        lz = zp - (geo[G_LO + 2] + iz * e)
        ex = e - lx
        xm = max(ix - 1, 0)
        xp1 = min(ix + 1, nx - 1)
        # the five ranges, branch-free (an empty one where a row is out of the grid or of
        # reach): the own row (the rest of s's cell, and the next cell when within reach),
        # then the rows (dy, dz) = (1, 0), (-1, 1), (0, 1), (1, 1)
        ey2 = (e - ly) * (e - ly)  # to the row above (dy = 1); below (dy = -1): ly^2
        ez2 = (e - lz) * (e - lz)
        up = iy + 1 < ny
        fw = iz + 1 < nz
        jyu = min(iy + 1, ny - 1)
        jzf = min(iz + 1, nz - 1)
        a0 = s + 1
        b0 = start[nx * (iy + ny * iz) + (xp1 if ex * ex < reach2 else ix) + 1]
        lo, hi = _row(nx, ny, jyu, iz, ix, xm, xp1, lx, ex, reach2 - ey2, up)
        a1 = start[lo]
        b1 = start[hi]
        lo, hi = _row(nx, ny, max(iy - 1, 0), jzf, ix, xm, xp1, lx, ex,
                      reach2 - ly * ly - ez2, iy >= 1 and fw)  # fmt: skip
        a2 = start[lo]
        b2 = start[hi]
        lo, hi = _row(nx, ny, iy, jzf, ix, xm, xp1, lx, ex, reach2 - ez2, fw)
        a3 = start[lo]
        b3 = start[hi]
        lo, hi = _row(nx, ny, jyu, jzf, ix, xm, xp1, lx, ex, reach2 - ey2 - ez2, up and fw)
        a4 = start[lo]
        b4 = start[hi]
        # the five ranges as one loop (one exit to mispredict, not five: 35 % of a build),
        # branch-free (a mispredicted branch per candidate costs more than the test): each
        # candidate is written and kept when it is a pair; unsigned indices (no wraparound
        # test per access)
        c1 = b0 - a0
        c2 = c1 + b1 - a1
        c3 = c2 + b2 - a2
        c4 = c3 + b3 - a3
        for n in range(c4 + b4 - a4):
            off = a0
            off = a1 - c1 if n >= c1 else off
            off = a2 - c2 if n >= c2 else off
            off = a3 - c3 if n >= c3 else off
            off = a4 - c4 if n >= c4 else off
            t = np.uint64(n + off)
            rx = xp - sX[0, t]
            ry = yp - sX[1, t]
            rz = zp - sX[2, t]
            ok = rx * rx + ry * ry + rz * rz < reach2
            if selfc:  # (the same every candidate: predicted)
                # same body: not lattice neighbours (contact._skip, written out)
                q = np.uint64(order[t])
                far = ((abs(grid[p, 0] - grid[q, 0]) > 1) | (abs(grid[p, 1] - grid[q, 1]) > 1)
                       | (abs(grid[p, 2] - grid[q, 2]) > 1))  # fmt: skip
                ok &= far if sB[t] == bp else bodies
            else:
                ok &= (sB[t] != bp) & bodies
            k = np.uint64(min(m, cap))
            PA[0, k] = s
            PA[1, k] = n + off
            m += ok
    return m


@njit(inline="always")
def _row(nx, ny, jy, jz, ix, xm, xp1, lx, ex, w2, valid):
    """The cells of grid row (jy, jz) within reach of a particle in cell column ix (``lx``,
    ``ex``: its distances to the cell's lower and upper x faces; ``w2``: reach^2 less the
    squared distance to the row), as indices (lo, hi) of ``start``: the range
    ``start[lo]:start[hi]``; lo = hi (empty) when the row is not ``valid`` or out of reach.
    Scalars only (no array: see :func:`list_pairs`)."""
    row = nx * (jy + ny * jz)
    lo = row + (xm if lx * lx < w2 else ix)
    hi = row + (xp1 if ex * ex < w2 else ix) + 1
    return lo, (hi if valid and w2 > 0.0 else lo)


@njit(cache=True, nogil=True, parallel=True)
def fill_rows(pairs, PA, order, arow, X, surf, rs, cnt, cown, nbr, act, ar, tw, own0, orow, trow,
              urow, nrows, ors, ocnt, onbr, oact, oar, Xb):  # fmt: skip
    """Pass 2: the ``pairs`` of :func:`list_pairs` into both rows (``rs`` the row starts, ``cnt``
    the counts, ``cown`` scratch; ``nbr`` the partners, ``tw`` each owner slot's twin,
    ``own0[i]`` row i's first owner slot; ``orow[:nrows[0]]`` the rows that own pairs,
    ``trow[:nrows[1]]`` those with twin slots, ``urow[:nrows[2]]`` those with any, in order:
    the force kernels skip the others), the anchors ``act, ar`` carried over from the previous
    list ``ors, ocnt, onbr, oact, oar`` (same rows), and ``Xb`` the build positions. Returns
    the slots used."""
    R = surf.shape[0]
    rs[0] = 0
    cnt[:] = 0
    cown[:] = 0
    for m in range(pairs):
        i = arow[order[PA[0, m]]]
        j = arow[order[PA[1, m]]]
        cnt[i] += 1
        cnt[j] += 1
        cown[min(i, j)] += 1
    no = nt = nu = 0
    for i in range(R):
        rs[i + 1] = rs[i] + cnt[i]
        own0[i] = rs[i + 1] - cown[i]
        orow[no] = trow[nt] = urow[nu] = i
        no += cown[i] > 0
        nt += own0[i] > rs[i]
        nu += cnt[i] > 0
        cnt[i] = 0  # (now the twin slots written, and cown the owner slots)
        cown[i] = 0
    nrows[0] = no
    nrows[1] = nt
    nrows[2] = nu
    for m in range(pairs):  # in the order of the pairs' first sorted particle
        p = order[PA[0, m]]
        q = order[PA[1, m]]
        i = arow[p]
        j = arow[q]
        if j < i:  # the owner: the lower row
            i, j = j, i
            p, q = q, p
        kp = own0[i] + cown[i]
        kq = rs[j] + cnt[j]
        cown[i] += 1
        cnt[j] += 1
        nbr[kp] = q
        nbr[kq] = p
        tw[kp] = kq
    for i in prange(R):
        cnt[i] = rs[i + 1] - rs[i]
        _carry(i, rs, cnt, nbr, act, ar, ors, ocnt, onbr, oact, oar)
        p = surf[i]
        Xb[0, i] = X[0, p]
        Xb[1, i] = X[1, p]
        Xb[2, i] = X[2, p]
    return rs[R]


@njit(inline="always")
def _carry(i, rs, cnt, nbr, act, ar, ors, ocnt, onbr, oact, oar):
    """Row i's anchors from the previous list: both list the partners in about the same
    (sorted) order, so the search resumes after the last match."""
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
