"""Compiled sweeps of Vertex Block Descent (Chen et al. 2024) over a mass-spring lattice.

One backward-Euler step minimises the incremental potential

    G(x) = sum_i m/(2h^2) |x_i - y_i|^2 + sum_springs k/2 (l - L)^2 + D(x) + friction(x),

``y = x_t + h v_t + h^2 (g + F/m)`` the inertial target, ``D`` the backward-Euler damping
potential ``b/(2h) ((dx_i - dx_j).u)^2`` along each spring axis (``dx = x - x_t``) plus the air
drag ``c/(2h) |dx|^2``. Each iteration visits the particles colour by colour; a particle's step
is one Newton step on G restricted to its own 3 coordinates, a 3x3 solve. Particles of one
colour share no spring (the lattice's coordinate parity), so a colour is one race-free parallel
loop: every iteration writes only its own particle and reads its neighbours, which are of other
colours.

Floor contact is a hard constraint in the particle's own solve (``y_i >= floor``); its
multiplier ``lam`` [N] is the normal force, and Coulomb friction is IPC's smoothed lagged model
(Li et al. 2020, as in VBD): a dissipation ``mu lam f0(|u|)`` of the tangential displacement
``u`` over the step, which is a stiff tangential spring below ``eps`` (sticking) and a force of
magnitude ``mu lam`` above it (sliding).

All arrays float64, ``(3, Q)`` struct of arrays in the sweeps' own particle order
(``grid.SweepGrid``: colour-major, padded to whole blocks), where a particle's neighbour in one
slot is at a constant index offset along a run, so a colour is swept with contiguous SIMD loads.
"""

from __future__ import annotations

import functools

import numpy as np
from numba import njit, prange

from softbody_server.physics.solvers.vbd.contacts import block_contacts, snapshot, touching
from softbody_server.physics.volume import cell_cofactor


@njit(inline="always")
def _volume_local(p, X, vpc, vcells, vMinv, vcoef, vS):
    """The volume term's (``physics.volume``) force on particle ``p`` and its Gauss-Newton
    Hessian block, from the (at most 8) cells of which ``p`` is corner ``k``: per cell
    ``-kappa V0 (J - 1) g`` and ``kappa V0 g g^T``, ``g = dJ/dx_p``. A cell's 8 corners have 8
    different coordinate parities, so within one colour only ``p`` moves: race-free."""
    fx = fy = fz = hxx = hyy = hzz = hxy = hxz = hyz = 0.0
    for kk in range(8):
        c = vpc[p, kk]
        if c < 0:
            continue
        m = vMinv[c]
        jm1, c00, c01, c02, c10, c11, c12, c20, c21, c22 = cell_cofactor(
            c, X, vcells, vMinv, vS, 0.0, 1.0
        )
        # g = dJ/dx_p = C M^T s_k: w = M^T s_k, g = C w
        w0 = m[0, 0] * vS[kk, 0] + m[1, 0] * vS[kk, 1] + m[2, 0] * vS[kk, 2]
        w1 = m[0, 1] * vS[kk, 0] + m[1, 1] * vS[kk, 1] + m[2, 1] * vS[kk, 2]
        w2 = m[0, 2] * vS[kk, 0] + m[1, 2] * vS[kk, 1] + m[2, 2] * vS[kk, 2]
        gx = c00 * w0 + c01 * w1 + c02 * w2
        gy = c10 * w0 + c11 * w1 + c12 * w2
        gz = c20 * w0 + c21 * w1 + c22 * w2
        co = vcoef[c]
        fx -= co * jm1 * gx
        fy -= co * jm1 * gy
        fz -= co * jm1 * gz
        hxx += co * gx * gx
        hyy += co * gy * gy
        hzz += co * gz * gz
        hxy += co * gx * gy
        hxz += co * gx * gz
        hyz += co * gy * gz
    return fx, fy, fz, hxx, hyy, hzz, hxy, hxz, hyz


@njit(inline="always")
def _translate(X, Xt, Y, order, group, ngroups, lam, mh2, ch, floor_on, floor_y, mu, eps, T, C,
               hold):  # fmt: skip
    """The coarse correction: each group's (body's) active particles moved by the translation
    that minimises G over translations (exactly: springs and damping do not change, the
    inertia, drag and friction terms are convex in it; particles stay above the floor).

    Gauss-Seidel alone removes a stiff body's translation error at a rate of about
    ``m / (h^2 k)`` per sweep (a pushed or sliding body would lag its force by many steps);
    this step removes it at once. ``T (ngroups, 8)``, ``C (A,) int64`` scratch; groups with
    ``hold[g]`` (touching another body: the step ignores contacts) are not moved.
    """
    A = order.shape[0]
    for g in range(ngroups):
        for a in range(8):
            T[g, a] = 0.0
        T[g, 4] = -1e300  # the largest (floor - y): how far down the group may not go
    w = mh2 + ch
    for q in range(A):
        p = order[q]
        g = group[q]
        for a in range(3):
            T[g, a] += mh2 * (X[a, p] - Y[a, p]) + ch * (X[a, p] - Xt[a, p])
        T[g, 3] += 1.0
        if floor_on:
            T[g, 4] = max(T[g, 4], floor_y - X[1, p])
    for g in range(ngroups):
        n = T[g, 3]
        if n == 0.0:
            continue
        ty = -T[g, 1] / (w * n)
        if floor_on:
            ty = max(ty, T[g, 4])
        T[g, 5] = -T[g, 0] / (w * n)
        T[g, 6] = ty
        T[g, 7] = -T[g, 2] / (w * n)
    if floor_on and mu > 0.0:
        nc = 0  # the contacts, once (the iterations below visit only them)
        for q in range(A):
            if lam[order[q]] > 0.0:
                C[nc] = q
                nc += 1
        # horizontal translation with the contacts' friction: a few majorise-minimise steps
        for g in range(ngroups):
            n = T[g, 3]
            if n == 0.0 or T[g, 6] > 0.0:
                continue  # lifting off: no friction
            gx0 = T[g, 0]
            gz0 = T[g, 2]
            tx = 0.0
            tz = 0.0
            for _ in range(16):
                gx = gx0 + w * n * tx
                gz = gz0 + w * n * tz
                hxx = w * n
                hzz = w * n
                hxz = 0.0
                for ci in range(nc):
                    q = C[ci]
                    if group[q] != g:
                        continue
                    p = order[q]
                    ux = X[0, p] + tx - Xt[0, p]
                    uz = X[2, p] + tz - Xt[2, p]
                    s = np.sqrt(ux * ux + uz * uz)
                    ml = mu * lam[p]
                    if s < eps:
                        f1s = (2.0 - s / eps) / eps
                        gx += ml * f1s * ux
                        gz += ml * f1s * uz
                        hxx += ml * f1s
                        hzz += ml * f1s
                    else:
                        gx += ml * ux / s
                        gz += ml * uz / s
                        # majorising (IRLS) curvature mu lam / s >= the exact one: each step
                        # lowers the convex objective (a plain Newton step can overshoot)
                        hxx += ml / s
                        hzz += ml / s
                det = hxx * hzz - hxz * hxz
                dx = -(hzz * gx - hxz * gz) / det
                dz = -(hxx * gz - hxz * gx) / det
                tx += dx
                tz += dz
                if abs(dx) + abs(dz) < 1e-12:
                    break
            T[g, 5] = tx
            T[g, 7] = tz
    for q in range(A):
        p = order[q]
        g = group[q]
        if hold[g]:
            continue
        X[0, p] += T[g, 5]
        X[1, p] += T[g, 6]
        X[2, p] += T[g, 7]


@njit(inline="always")
def _block_forces(X, Xt, Y, run_ptr, runs, bits, slot_rest, rest_tab, kscale_tab, k, bh, inert,
                  blk, s, n, f, UNIFORM, DAMP):  # fmt: skip
    """Force and Hessian of ``G`` on the particles ``s .. s + n`` of block ``blk`` (permuted
    order, ``grid.SweepGrid``) into ``f (9, VB)``: ``f[0:3]`` the force, ``f[3:9]`` the Hessian
    ``xx, yy, zz, xy, xz, yz``. Per slot, one contiguous loop per run of constant offset (the
    neighbour at ``p + offset``), lanes without the spring masked: the SIMD path."""
    for i in range(n):
        p = np.uintp(s + i)
        f[0, i] = -inert * (X[0, p] - Y[0, p])
        f[1, i] = -inert * (X[1, p] - Y[1, p])
        f[2, i] = -inert * (X[2, p] - Y[2, p])
        f[3, i] = inert
        f[4, i] = inert
        f[5, i] = inert
        f[6, i] = 0.0
        f[7, i] = 0.0
        f[8, i] = 0.0
    K = slot_rest.shape[0]
    for kk in range(K):
        L0 = slot_rest[kk]
        for r in range(run_ptr[blk * K + kk], run_ptr[blk * K + kk + 1]):
            i0 = np.int64(runs[r, 0])
            i1 = i0 + np.int64(runs[r, 1])
            o = np.int64(runs[r, 2])
            lo = np.int64(runs[r, 3])
            hi = np.int64(runs[r, 4])
            for i in range(i0, i1):
                q = np.uintp(i)
                p = np.uintp(s + i)
                j = np.uintp(s + i + o)
                dx = X[0, p] - X[0, j]
                dy = X[1, p] - X[1, j]
                dz = X[2, p] - X[2, j]
                l2 = dx * dx + dy * dy + dz * dz
                has = (bits[p] >> kk) & 1
                if i < lo or i >= hi or l2 <= 1e-300:
                    has = 0
                w = np.float64(has)
                l = np.sqrt(max(l2, 1e-300))
                inv = 1.0 / l
                ux = dx * inv
                uy = dy * inv
                uz = dz * inv
                if UNIFORM:
                    ks = k
                    L = L0
                else:
                    ks = k * kscale_tab[kk, p]
                    L = rest_tab[kk, p]
                fs = -ks * (l - L)
                if DAMP:
                    rel = (
                        (X[0, p] - Xt[0, p] - (X[0, j] - Xt[0, j])) * ux
                        + (X[1, p] - Xt[1, p] - (X[1, j] - Xt[1, j])) * uy
                        + (X[2, p] - Xt[2, p] - (X[2, j] - Xt[2, j])) * uz
                    )
                    fs -= bh * rel
                a = ks * max(0.0, 1.0 - L * inv)
                c = ks - a + bh
                fs *= w
                a *= w
                c *= w
                f[0, q] += fs * ux
                f[1, q] += fs * uy
                f[2, q] += fs * uz
                f[3, q] += a + c * ux * ux
                f[4, q] += a + c * uy * uy
                f[5, q] += a + c * uz * uz
                f[6, q] += c * ux * uy
                f[7, q] += c * ux * uz
                f[8, q] += c * uy * uz


@njit(inline="always")
def _solve_move(p, X, Xt, f, i, FLOOR, floor_y, mu, eps):
    """The Newton step of particle ``p`` from its force and Hessian ``f[:, i]`` (a 3x3 SPD
    solve; on the floor y is fixed and friction enters the tangential 2x2 solve); moves
    ``X[:, p]``, returns the floor's normal force [N]."""
    fx = f[0, i]
    fy = f[1, i]
    fz = f[2, i]
    hxx = f[3, i]
    hyy = f[4, i]
    hzz = f[5, i]
    hxy = f[6, i]
    hxz = f[7, i]
    hyz = f[8, i]
    xi = X[0, p]
    yi = X[1, p]
    zi = X[2, p]
    c00 = hyy * hzz - hyz * hyz
    c01 = hxz * hyz - hxy * hzz
    c02 = hxy * hyz - hxz * hyy
    det = hxx * c00 + hxy * c01 + hxz * c02
    c11 = hxx * hzz - hxz * hxz
    c12 = hxy * hxz - hxx * hyz
    c22 = hxx * hyy - hxy * hxy
    inv_det = 1.0 / det
    sx = (c00 * fx + c01 * fy + c02 * fz) * inv_det
    sy = (c01 * fx + c11 * fy + c12 * fz) * inv_det
    sz = (c02 * fx + c12 * fy + c22 * fz) * inv_det
    lam = 0.0
    if FLOOR:
        if yi + sy < floor_y:
            sy = floor_y - yi
            bx = fx - hxy * sy
            bz = fz - hyz * sy
            d2 = hxx * hzz - hxz * hxz
            sx = (hzz * bx - hxz * bz) / d2
            sz = (hxx * bz - hxz * bx) / d2
            lam = hxy * sx + hyy * sy + hyz * sz - fy
            if lam > 0.0 and mu > 0.0:
                ux0 = xi - Xt[0, p]
                uz0 = zi - Xt[2, p]
                s = np.sqrt(ux0 * ux0 + uz0 * uz0)
                if s < eps:
                    f1s = (2.0 - s / eps) / eps
                else:
                    f1s = 1.0 / s
                cf = mu * lam * f1s
                bx -= cf * ux0
                bz -= cf * uz0
                h00 = hxx + cf
                h22 = hzz + cf
                d2 = h00 * h22 - hxz * hxz
                sx = (h22 * bx - hxz * bz) / d2
                sz = (h00 * bz - hxz * bx) / d2
    X[0, p] = xi + sx
    X[1, p] = yi + sy
    X[2, p] = zi + sz
    return lam


@njit(inline="always")
def _block_volume(X, active, s, n, f, vpc, vcells, vMinv, vcoef, vS):
    """The volume term's force and Hessian (:func:`_volume_local`) of the active particles
    ``s .. s + n`` added to ``f (9, VB)`` (layout as :func:`_block_forces`)."""
    for i in range(n):
        p = s + i
        if not active[p]:
            continue
        vfx, vfy, vfz, vxx, vyy, vzz, vxy, vxz, vyz = _volume_local(p, X, vpc, vcells, vMinv,
                                                                     vcoef, vS)  # fmt: skip
        f[0, i] += vfx
        f[1, i] += vfy
        f[2, i] += vfz
        f[3, i] += vxx
        f[4, i] += vyy
        f[5, i] += vzz
        f[6, i] += vxy
        f[7, i] += vxz
        f[8, i] += vyz


@njit(inline="always")
def _chebyshev(it, rho, omega, X, X1, X2, order, floor_on, floor_y):
    """Chebyshev semi-iterative acceleration (Wang 2015) after sweep ``it``: ``X`` moved to
    ``omega (X - X2) + X2`` (particles kept above the floor), ``X1, X2`` the two previous
    iterates shifted; returns the new ``omega``."""
    A = order.shape[0]
    if it == 1:
        omega = 2.0 / (2.0 - rho * rho)
    elif it > 1:
        omega = 4.0 / (4.0 - rho * rho * omega)
    if it >= 1:
        for q in prange(A):
            p = order[q]
            for a in range(3):
                x = omega * (X[a, p] - X2[a, p]) + X2[a, p]
                X2[a, p] = X1[a, p]
                X1[a, p] = x
                X[a, p] = x
            if floor_on and X[1, p] < floor_y:
                X[1, p] = floor_y
                X1[1, p] = floor_y
    else:
        for q in prange(A):
            p = order[q]
            for a in range(3):
                X2[a, p] = X1[a, p]
                X1[a, p] = X[a, p]
    return omega


@functools.cache
def grid_sweep_kernel(parallel: bool, uniform: bool, damp: bool, volume: bool = False,
                      contacts: bool = False):  # fmt: skip
    """The sweeps on the colour-major layout (``grid.SweepGrid``), SIMD over a colour's particles:
    ``sweeps(X, Xt, Y, blk_ptr, run_ptr, runs, bits, slot_rest, rest_tab, kscale_tab, active, k, bh,
    mh2, ch, floor_on, floor_y, mu, eps, iterations, rho, X1, X2, lam, order, group, ngroups, T, C,
    scratch, vpc, vcells, vMinv, vcoef, vS, hold, con)``, all positions ``(3, Q)`` in the grid's
    order;
    ``scratch (nblocks, 9, VB)``. ``k`` [N/m]; ``bh = b / h`` [N/m]; ``mh2 = m/h^2``, ``ch = c/h``
    (drag) [N/m]; ``floor_y`` [m], ``mu``, ``eps`` [m] the friction's sticking displacement. ``rho``
    in [0, 1): Chebyshev semi-iterative acceleration (Wang 2015) with that spectral radius estimate,
    0 = off; ``X1, X2`` its two previous iterates. ``lam (Q,)`` receives the floor's normal force
    [N] (0 off contact). ``order (A,) int32`` the active slots in colour order, ``group (A,) int32``
    their body, ``ngroups`` of them (0: no translation step, e.g. with pins), ``T`` its scratch and
    ``C`` (see :func:`_translate`). Returns the number of particles on the floor.

    ``volume``: the volume term (``physics.volume``) is in G (compile-time, so that the
    kernel without it is unchanged): after the block's spring forces, each particle's cells add
    their force and Gauss-Newton Hessian (:func:`_volume_local`), with ``vpc (Q, 8) int32`` the
    cell of which the slot is corner ``k`` (or -1; padding slots: -1), ``vcells (C, 8) int32``
    each cell's corners as slots of the grid's order, ``vMinv (C, 3, 3)``, ``vcoef (C,)``,
    ``vS (8, 3)`` float64 (``physics.volume.VolumeTerm``; placeholders when off). A cell's 8
    corners are of 8 different colours, so within a colour only the particle itself moves.

    ``contacts``: the body-body contacts are in G (compile-time), ``con`` their arguments
    (:meth:`.contacts.SweepContacts.args`); the count returned includes the particles with a
    pair in contact. ``hold (ngroups,)``: the bodies the translation step leaves.

    Within a colour the particles are independent (Jacobi inside a colour, Gauss-Seidel across
    colours), so the order of the slots inside a colour does not change the iteration; each
    particle's spring sum runs in the order of its neighbours' indices, as a CSR row would.
    """
    PAR = parallel
    UNIFORM = uniform
    DAMP = damp
    VOL = volume
    CONT = contacts

    @njit(parallel=PAR, fastmath=True, cache=True, nogil=True, error_model="numpy")
    def sweeps(X, Xt, Y, blk_ptr, run_ptr, runs, bits, slot_rest, rest_tab, kscale_tab, active,
               k, bh, mh2, ch, floor_on, floor_y, mu, eps, iterations, rho, X1, X2, lam, order,
               group, ngroups, T, C, scratch, vpc, vcells, vMinv, vcoef, vS, hold,
               con):  # fmt: skip
        _par = (PAR, UNIFORM, DAMP, VOL, CONT)  # the closure (numba's cache key) per variant
        A = order.shape[0]
        VBL = scratch.shape[2]
        inert = mh2 + ch
        omega = 1.0
        for it in range(iterations):
            for c in range(8):
                if CONT:
                    snapshot(X, con)
                for blk in prange(blk_ptr[c], blk_ptr[c + 1]):
                    s = blk * VBL
                    f = scratch[blk]
                    _block_forces(X, Xt, Y, run_ptr, runs, bits, slot_rest, rest_tab,
                                  kscale_tab, k, bh, inert, blk, s, VBL, f, UNIFORM,
                                  DAMP)  # fmt: skip
                    if VOL:
                        _block_volume(X, active, s, VBL, f, vpc, vcells, vMinv, vcoef, vS)
                    if CONT:
                        block_contacts(X, Xt, active, s, VBL, f, con)
                    if floor_on:
                        for i in range(VBL):
                            p = s + i
                            if active[p]:
                                lam[p] = _solve_move(p, X, Xt, f, i, True, floor_y, mu, eps)
                    else:
                        for i in range(VBL):
                            p = s + i
                            if active[p]:
                                _solve_move(p, X, Xt, f, i, False, floor_y, mu, eps)
            if ngroups > 0:
                if CONT:
                    touching(X, con, hold)
                _translate(X, Xt, Y, order, group, ngroups, lam, mh2, ch, floor_on, floor_y, mu,
                           eps, T, C, hold)  # fmt: skip
            if rho > 0.0:
                omega = _chebyshev(it, rho, omega, X, X1, X2, order, floor_on, floor_y)
        n = 0
        if floor_on:
            for q in range(A):
                if lam[order[q]] > 0.0:
                    n += 1
        if CONT:
            n += touching(X, con, hold)
        return n

    return sweeps


@njit(fastmath=True, cache=True, nogil=True, error_model="numpy")
def energy_change(Xt, X, springs, rest, kscale, k):
    """``E_spring(X) - E_spring(Xt)`` [J] over ``springs (S, 2)``, ``rest (S,)`` [m],
    ``kscale (S,)``, stiffness ``k`` [N/m] (one pass over both states)."""
    d = 0.0
    for s in range(springs.shape[0]):
        i = springs[s, 0]
        j = springs[s, 1]
        a = 0.0
        b = 0.0
        for c in range(3):
            u = X[c, j] - X[c, i]
            w = Xt[c, j] - Xt[c, i]
            a += u * u
            b += w * w
        ea = np.sqrt(a) - rest[s]
        eb = np.sqrt(b) - rest[s]
        d += kscale[s] * (ea * ea - eb * eb)
    return 0.5 * k * d
