"""The contact kernels: the gathered pair response with Coulomb anchors, and the pair count
with its elastic energy (the model: :mod:`softbody_server.physics.collide`)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from softbody_server.physics.collide.pairlist import moved_beyond
from softbody_server.physics.collide.slots import (
    F_ONE,
    F_TINY,
    F_ZERO,
    G_N,
    P_BODIES,
    P_C,
    P_D,
    P_K,
    P_KT,
    P_MU,
    P_SELF,
)

TINY = 1e-300  # (a normal float64, below the rounding of any squared length the kernels meet)
TINY32 = 1e-30  # (the same for float32 models: a normal float32)


@njit(inline="always")
def _skip(p, q, body, grid, bodies, selfc):
    """True when the pair (p, q) never collides: lattice neighbours, or a kind not asked for."""
    if body[q] == body[p]:
        if not selfc:
            return True
        return (abs(grid[p, 0] - grid[q, 0]) <= 1 and abs(grid[p, 1] - grid[q, 1]) <= 1
                and abs(grid[p, 2] - grid[q, 2]) <= 1)  # fmt: skip
    return not bodies


@njit(inline="always")
def _friction(k, act, ar, rx, ry, rz, nxv, nyv, nzv, wx, wy, wz, wn, fn, mu, kt, cn, zero, one,
              tiny):  # fmt: skip
    """The pair's tangential force (gx, gy, gz) from its anchor in list slot ``k`` (``act[k]``:
    it has one, ``ar[k]``: the relative position r - s where its spring is relaxed); the
    anchor the pair keeps is written back to the slot, ``act[k]`` = 2 when the pair sticks
    (neither limit clamped the force: its tangential stiffness is ``k_t``, which the
    implicit-euler solve puts into its matrix), 1 when it slides. ``zero, one, tiny``: 0, 1 and
    ``TINY`` in the model's dtype."""
    sx = sy = sz = zero
    stick = 1
    if act[k]:
        stick = 2
        sx = rx - ar[k, 0]
        sy = ry - ar[k, 1]
        sz = rz - ar[k, 2]
        sn = sx * nxv + sy * nyv + sz * nzv
        sx -= sn * nxv
        sy -= sn * nyv
        sz -= sn * nzv
        s2 = sx * sx + sy * sy + sz * sz
        smax = mu * fn / kt
        # slide: the anchor follows to the cone (branch-free: which one is unpredictable;
        # + tiny: s = 0 gives a finite quotient under fastmath, and leaves any other s2 as is)
        stick = 1 if s2 > smax * smax else 2
        sc = min(one, smax / math.sqrt(s2 + tiny))
        sx *= sc
        sy *= sc
        sz *= sc
    ar[k, 0] = rx - sx
    ar[k, 1] = ry - sy
    ar[k, 2] = rz - sz
    tx = wx - wn * nxv
    ty = wy - wn * nyv
    tz = wz - wn * nzv
    gx = -kt * sx - cn * tx
    gy = -kt * sy - cn * ty
    gz = -kt * sz - cn * tz
    g2 = gx * gx + gy * gy + gz * gz
    lim = mu * fn
    stick = 1 if g2 > lim * lim else stick
    sc = min(one, lim / math.sqrt(g2 + tiny))
    gx *= sc
    gy *= sc
    gz *= sc
    act[k] = stick
    return gx, gy, gz


@njit(inline="always")
def _owned(i, p, X, V, par, rs, cnt, nbr, act, ar, tw, own0, pf, F):
    """Row ``i`` (particle p): its owned pairs (slots ``own0[i]:``), each evaluated once, in
    the dtype of ``par`` (``ContactTerm.fpar``: the model's):
    ``F[:, p] +=`` their forces; each twin slot (the partner's slot of the pair) gets the
    negated force in ``pf`` (0: no contact) and the mirrored anchor (flag, ``-ar``: what the
    partner's side of the same formula gives, exactly negated)."""
    p = np.uint64(p)  # (unsigned indices: no wraparound test per access, ~10 % of the loop)
    fx = F[0, p]
    fy = F[1, p]
    fz = F[2, p]
    d = par[P_D]
    d2 = d * d
    kc = par[P_K]
    cn = par[P_C]
    mu = par[P_MU]
    kt = par[P_KT]
    zero = par[F_ZERO]
    one = par[F_ONE]
    tiny = par[F_TINY]
    xp = X[0, p]
    yp = X[1, p]
    zp = X[2, p]
    for kk in range(own0[i], rs[i] + cnt[i]):
        k = np.uint64(kk)
        q = np.uint64(nbr[k])
        j = np.uint64(tw[k])
        rx = xp - X[0, q]
        ry = yp - X[1, q]
        rz = zp - X[2, q]
        r2 = rx * rx + ry * ry + rz * rz
        pf[j, 0] = pf[j, 1] = pf[j, 2] = 0.0
        if r2 >= d2 or r2 == 0.0:
            act[k] = act[j] = 0  # not in contact: its anchor is gone
            continue
        r = math.sqrt(r2)
        ir = one / r
        nxv = rx * ir
        nyv = ry * ir
        nzv = rz * ir
        wx = V[0, p] - V[0, q]
        wy = V[1, p] - V[1, q]
        wz = V[2, p] - V[2, q]
        wn = wx * nxv + wy * nyv + wz * nzv
        fn = kc * (d - r) - cn * wn
        if fn <= 0.0:
            act[k] = act[j] = 0
            continue
        gx = gy = gz = zero
        if mu > 0.0:
            gx, gy, gz = _friction(k, act, ar, rx, ry, rz, nxv, nyv, nzv, wx, wy, wz, wn, fn,
                                   mu, kt, cn, zero, one, tiny)  # fmt: skip
            act[j] = act[k]
            ar[j, 0] = -ar[k, 0]
            ar[j, 1] = -ar[k, 1]
            ar[j, 2] = -ar[k, 2]
        else:
            act[k] = act[j] = 0
        ux = fn * nxv + gx
        uy = fn * nyv + gy
        uz = fn * nzv + gz
        fx += ux
        fy += uy
        fz += uz
        pf[j, 0] = -ux
        pf[j, 1] = -uy
        pf[j, 2] = -uz
    F[0, p] = fx
    F[1, p] = fy
    F[2, p] = fz


@njit(cache=True, nogil=True, fastmath=True, parallel=True)
def contact_forces_parallel(surf, X, V, par, rs, cnt, nbr, act, ar, tw, own0, orow, trow, urow,
                            nrows, pf, F):  # fmt: skip
    """``F += contact forces at (X, V)`` for the particles with list slots (``F`` holds the
    external forces; the pair list is valid for X), each pair evaluated once, at its owner slot
    (:mod:`.build`): a parallel pass over the rows that own pairs (``orow[:nrows[0]]``; each
    writes its own column, its owned slots and their twins, each twin written by its one
    owner), then a parallel pass adding the twin slots' forces ``pf`` of each row that has
    some (``trow[:nrows[1]]``) in slot order: race-free, the same sums on any thread count
    (and as :func:`contact_forces_rows`), and Newton's third law to rounding."""
    for ii in prange(nrows[0]):
        i = orow[ii]
        _owned(i, surf[i], X, V, par, rs, cnt, nbr, act, ar, tw, own0, pf, F)
    for ii in prange(nrows[1]):
        i = trow[ii]
        _twins(i, surf[i], rs, own0, pf, F)


@njit(cache=True, nogil=True, fastmath=True, parallel=True)
def contact_forces_rows(surf, X, V, par, rs, cnt, nbr, act, ar, tw, own0, orow, trow, urow,
                        nrows, pf, F):  # fmt: skip
    """:func:`contact_forces_parallel` in one pass over the rows with slots (``urow[:nrows[2]]``,
    in order), ONE THREAD ONLY: each row's owned pairs, then its twin slots, which its partners'
    rows wrote before (a pair's owner is the lower row); the same sums, without a second pass
    over the rows (10-20 % of the force pass). ``prange``: numba compiles this loop body much
    faster with ``parallel`` than without (1.5x on ``drop``)."""
    for ii in prange(nrows[2]):
        i = urow[ii]
        p = surf[i]
        _owned(i, p, X, V, par, rs, cnt, nbr, act, ar, tw, own0, pf, F)
        _twins(i, p, rs, own0, pf, F)


@njit(inline="always")
def _twins(i, p, rs, own0, pf, F):
    """``F[:, p] +=`` the forces of row i's twin slots ``pf[rs[i]:own0[i]]``, in slot order."""
    if own0[i] == rs[i]:
        return
    p = np.uint64(p)
    fx = F[0, p]
    fy = F[1, p]
    fz = F[2, p]
    for kk in range(rs[i], own0[i]):
        k = np.uint64(kk)
        fx += pf[k, 0]
        fy += pf[k, 1]
        fz += pf[k, 2]
    F[0, p] = fx
    F[1, p] = fy
    F[2, p] = fz


@njit(cache=True, nogil=True)
def contact_step(check, single, body_rows, Xb, dbox, allow, selfc, half2, f_ext, surf, X, V, par,
                 rs, cnt, nbr, act, ar, tw, own0, orow, trow, urow, nrows, pf, F):  # fmt: skip
    """One substep's contact term in one call: when ``check`` and the list may miss a contact
    at X (:func:`.pairlist.moved_beyond`, its arguments first), returns True and leaves ``F``
    as it was (the caller rebuilds the list and calls again without ``check``); else ``F =
    f_ext`` plus the contact forces (:func:`contact_forces_rows` when ``single``: a process of
    one thread, else :func:`contact_forces_parallel`) and returns False. The same arithmetic
    as the separate calls (bit-identical), less two dispatches and a NumPy copy (about 5 us of
    a 16,000-particle substep's 0.2 ms contact term)."""
    if check and moved_beyond(X, surf, body_rows, Xb, dbox, allow, selfc, half2):
        return True
    for a in range(3):
        for p in range(F.shape[1]):
            F[a, p] = f_ext[a, p]
    args = (surf, X, V, par, rs, cnt, nbr, act, ar, tw, own0, orow, trow, urow, nrows, pf, F)
    if single:
        contact_forces_rows(*args)
    else:
        contact_forces_parallel(*args)
    return False


@njit(cache=True, nogil=True)
def contact_pairs(X, body, grid, geo, cid, start, order, par, arow, rs, cnt, nbr, act, ar,
                  out_energy):  # fmt: skip
    """Number of colliding pairs (p < q) and their elastic energy summed into
    ``out_energy[0]`` (grid already built): ``1/2 k_c (d - r)^2`` normal, plus the tangential
    anchor spring's ``1/2 k_t |s|^2`` with s as the next force evaluation takes it (within the
    friction cone of the elastic normal force; the anchor from the pair list's slot of (p, q))."""
    d = par[P_D]
    kc = par[P_K]
    kt = par[P_KT]
    mu = par[P_MU]
    bodies = par[P_BODIES] != 0
    selfc = par[P_SELF] != 0
    nx = int(geo[G_N])
    ny = int(geo[G_N + 1])
    nz = int(geo[G_N + 2])
    n = 0
    e = 0.0
    for p in range(X.shape[1]):
        c = cid[p]
        if c < 0:
            continue
        ix = c % nx
        iy = (c // nx) % ny
        iz = c // (nx * ny)
        for jz in range(max(iz - 1, 0), min(iz + 2, nz)):
            for jy in range(max(iy - 1, 0), min(iy + 2, ny)):
                row = nx * (jy + ny * jz)
                for s in range(start[row + max(ix - 1, 0)], start[row + min(ix + 1, nx - 1) + 1]):
                    q = order[s]
                    if q <= p or _skip(p, q, body, grid, bodies, selfc):
                        continue
                    r2 = 0.0
                    for a in range(3):
                        r2 += (X[a, p] - X[a, q]) ** 2
                    if r2 < d * d:
                        r = math.sqrt(r2)
                        pen = d - r
                        e += 0.5 * kc * pen * pen
                        n += 1
                        row_a = arow[p]
                        if mu <= 0.0 or row_a < 0 or r == 0.0:
                            continue
                        for k in range(rs[row_a], rs[row_a] + cnt[row_a]):
                            if nbr[k] != q or not act[k]:
                                continue
                            s2 = 0.0
                            sn = 0.0
                            for a in range(3):
                                sn += (X[a, p] - X[a, q] - ar[k, a]) * (X[a, p] - X[a, q])
                            sn /= r
                            for a in range(3):
                                sa = X[a, p] - X[a, q] - ar[k, a]
                                sa -= sn * (X[a, p] - X[a, q]) / r
                                s2 += sa * sa
                            smax = mu * kc * pen / kt
                            s2 = min(s2, smax * smax)
                            e += 0.5 * kt * s2
                            break
    out_energy[0] = e
    return n
