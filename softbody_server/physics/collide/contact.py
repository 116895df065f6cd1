"""The contact kernels: the gathered pair response with Coulomb anchors, and the pair count
with its elastic energy (the model: :mod:`softbody_server.physics.collide`)."""

from __future__ import annotations

import math

from numba import njit, prange

from softbody_server.physics.collide.slots import (
    ANCHORS,
    G_E,
    G_LO,
    G_N,
    P_BODIES,
    P_C,
    P_D,
    P_K,
    P_KT,
    P_MU,
    P_SELF,
)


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
def _friction(q, row_a, n_old, n_new, rx, ry, rz, nxv, nyv, nzv, wx, wy, wz, wn, fn, mu, kt, cn,
              aq, ar, bq, br):  # fmt: skip
    """The pair's tangential force (gx, gy, gz) from its anchor in ``aq, ar`` (the last
    buffer's row ``row_a``, ``n_old`` used), the anchor kept in ``bq, br`` (slot ``n_new``,
    when one is free); returns the force and the new slot count."""
    # the pair's anchor (stored relative position r - s), if it has one
    sx = sy = sz = 0.0
    for k in range(n_old):
        if aq[row_a, k] == q:
            sx = rx - ar[row_a, k, 0]
            sy = ry - ar[row_a, k, 1]
            sz = rz - ar[row_a, k, 2]
            sn = sx * nxv + sy * nyv + sz * nzv
            sx -= sn * nxv
            sy -= sn * nyv
            sz -= sn * nzv
            sm = math.sqrt(sx * sx + sy * sy + sz * sz)
            smax = mu * fn / kt
            if sm > smax:  # slide: the anchor follows to the cone
                sc = smax / sm
                sx *= sc
                sy *= sc
                sz *= sc
            break
    if n_new < ANCHORS:
        bq[row_a, n_new] = q
        br[row_a, n_new, 0] = rx - sx
        br[row_a, n_new, 1] = ry - sy
        br[row_a, n_new, 2] = rz - sz
        n_new += 1
    tx = wx - wn * nxv
    ty = wy - wn * nyv
    tz = wz - wn * nzv
    gx = -kt * sx - cn * tx
    gy = -kt * sy - cn * ty
    gz = -kt * sz - cn * tz
    gm = math.sqrt(gx * gx + gy * gy + gz * gz)
    if gm > mu * fn:
        sc = mu * fn / gm
        gx *= sc
        gy *= sc
        gz *= sc
    return gx, gy, gz, n_new


@njit(inline="always")
def _gather(p, X, V, body, grid, geo, cid, start, order, sX, par, arow, aq, ar, an, bq, br, bn,
            F_ext, F):  # fmt: skip
    fx = F_ext[0, p]
    fy = F_ext[1, p]
    fz = F_ext[2, p]
    c = cid[p]
    row_a = arow[p]
    n_new = 0
    if c >= 0:
        d = par[P_D]
        d2 = d * d
        kc = par[P_K]
        cn = par[P_C]
        mu = par[P_MU]
        kt = par[P_KT]
        n_old = an[row_a] if row_a >= 0 else 0
        bodies = par[P_BODIES] != 0
        selfc = par[P_SELF] != 0
        e = geo[G_E]
        nx = int(geo[G_N])
        ny = int(geo[G_N + 1])
        nz = int(geo[G_N + 2])
        xp = X[0, p]
        yp = X[1, p]
        zp = X[2, p]
        ix = c % nx
        iy = (c // nx) % ny
        iz = c // (nx * ny)
        # distances from the particle to its cell's lower and upper faces in y and z
        ly = yp - (geo[G_LO + 1] + iy * e)
        lz = zp - (geo[G_LO + 2] + iz * e)
        x0 = max(ix - 1, 0)
        x1 = min(ix + 1, nx - 1)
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
                if ey * ey + ez * ez >= d2:
                    continue  # the whole row is farther than d
                row = nx * (jy + ny * jz)
                for s in range(start[row + x0], start[row + x1 + 1]):
                    rx = xp - sX[0, s]
                    ry = yp - sX[1, s]
                    rz = zp - sX[2, s]
                    r2 = rx * rx + ry * ry + rz * rz
                    if r2 >= d2 or r2 == 0.0:
                        continue  # too far, or p itself
                    q = order[s]
                    if _skip(p, q, body, grid, bodies, selfc):
                        continue
                    r = math.sqrt(r2)
                    nxv = rx / r
                    nyv = ry / r
                    nzv = rz / r
                    wx = V[0, p] - V[0, q]
                    wy = V[1, p] - V[1, q]
                    wz = V[2, p] - V[2, q]
                    wn = wx * nxv + wy * nyv + wz * nzv
                    fn = kc * (d - r) - cn * wn
                    if fn <= 0.0:
                        continue
                    fx += fn * nxv
                    fy += fn * nyv
                    fz += fn * nzv
                    if mu > 0.0 and row_a >= 0:
                        gx, gy, gz, n_new = _friction(q, row_a, n_old, n_new, rx, ry, rz, nxv,
                                                      nyv, nzv, wx, wy, wz, wn, fn, mu, kt, cn,
                                                      aq, ar, bq, br)  # fmt: skip
                        fx += gx
                        fy += gy
                        fz += gz
    if row_a >= 0:
        bn[row_a] = n_new
    F[0, p] = fx
    F[1, p] = fy
    F[2, p] = fz


@njit(cache=True, nogil=True, fastmath=True, parallel=True)
def contact_forces_parallel(n_in, X, V, body, grid, geo, cid, start, order, sX, par, arow, aq,
                            ar, an, bq, br, bn, F_ext, F):  # fmt: skip
    """``F += contact forces at (X, V)`` for the ``n_in`` particles in the grid (already built;
    ``F`` holds ``F_ext``, the anchors' new counts ``bn`` zeros): a parallel gather in sorted
    order, race-free (each particle writes its own column and anchor row). Also the one-thread
    path: numba compiles this loop body 6x faster than the same loop without ``parallel``
    (2 x 22^3 bodies: 1.3 vs 7.9 ms on one thread)."""
    for s in prange(n_in):
        _gather(order[s], X, V, body, grid, geo, cid, start, order, sX, par, arow, aq, ar, an,
                bq, br, bn, F_ext, F)  # fmt: skip


@njit(cache=True, nogil=True)
def contact_pairs(X, body, grid, geo, cid, start, order, par, arow, aq, ar, an, out_energy):
    """Number of colliding pairs (p < q) and their elastic energy summed into
    ``out_energy[0]`` (grid already built): ``1/2 k_c (d - r)^2`` normal, plus the tangential
    anchor spring's ``1/2 k_t |s|^2`` with s as the next force evaluation takes it (within the
    friction cone of the elastic normal force)."""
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
                        for k in range(an[row_a]):
                            if aq[row_a, k] != q:
                                continue
                            s2 = 0.0
                            sn = 0.0
                            for a in range(3):
                                sn += (X[a, p] - X[a, q] - ar[row_a, k, a]) * (X[a, p] - X[a, q])
                            sn /= r
                            for a in range(3):
                                sa = X[a, p] - X[a, q] - ar[row_a, k, a]
                                sa -= sn * (X[a, p] - X[a, q]) / r
                                s2 += sa * sa
                            smax = mu * kc * pen / kt
                            s2 = min(s2, smax * smax)
                            e += 0.5 * kt * s2
                            break
    out_energy[0] = e
    return n
