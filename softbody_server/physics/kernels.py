"""Compiled kernels of the step: spring forces gathered per particle, fused with the update.

Layout (struct of arrays, chosen for SIMD): positions ``X (3, P)``, velocities ``V (3, P)``;
the neighbour of ``p`` along lattice direction (slot) ``k`` is read at a constant index offset
over a whole block or a run of particles (``_SPRING_LOOP_DOC``, ``physics.layout``), so every
body, carved mesh lattice or full block, is stepped with contiguous SIMD loads.

Race freedom: every parallel loop runs over blocks of particles and writes only the particles
of its own block; each spring is evaluated from both of its ends (gather), so no two iterations
write the same element.

Effects are compile-time constants: :func:`explicit_step_kernel` builds one specialised kernel
per set of enabled effects (a closure whose flags numba folds), so a disabled effect is absent
from the machine code and leaves results bit-identical to a scene that never had it.

Scalars travel in one coefficient array ``c`` of the state's dtype (see ``C_*`` indices) so that
float32 kernels never promote to float64.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numba
import numpy as np
from numba import njit, prange

BLOCK = 256  # particles per parallel work item (fits L1 with its 3 force accumulators)

# indices into the coefficient array c
C_K, C_B, C_INV_M, C_H = 0, 1, 2, 3
C_GX, C_GY, C_GZ = 4, 5, 6
C_FX, C_FY, C_FZ = 7, 8, 9
C_FLOOR_Y, C_FLOOR_MU, C_FLOOR_E = 10, 11, 12
C_DRAG, C_VMAX, C_VERLET_F = 13, 14, 15
C_COUNT = 16


class Effects(NamedTuple):
    """Which terms the step contains (each False term is compiled out)."""

    damping: bool = False  # spring damping along the axis
    gravity: bool = False
    global_force: bool = False  # one force vector on every particle
    local_force: bool = False  # per-particle external force array
    floor: bool = False  # ground plane y = floor_y with friction
    frozen: bool = False  # pinned or removed particles do not move
    drag: bool = False  # linear air drag
    clamp: bool = False  # per-particle speed clamp
    table: bool = False  # per-slot rest length / stiffness tables (non-uniform springs)


def _consts(dtype):
    t = np.dtype(dtype).type
    tiny = t(1e-30)
    return t(0), t(1), t(2), tiny


_SPRING_LOOP_DOC = """The spring (+ damping) force on every particle of one block ``s .. s + n``.

Per slot ``k``, a block whose springs all join ``p`` to ``p + off[k]`` (``mode[blk, k] == 1``;
typical of full blocks in grid order) is one contiguous loop over the block; any other block is
cut into *runs* (``physics.layout``: rows ``run_ptr[blk * K + k] ..`` of ``runs``, each
``(loop start, loop length, offset, first, end)``), stretches ``first .. end`` of particles whose
springs in slot ``k`` share one offset, each again a contiguous loop (a carved lattice's offsets
are constant along a grid row), widened to whole SIMD vectors where that stays in bounds. Either
way the neighbour is read with contiguous SIMD loads at ``p + offset``; lanes without the spring
(bit ``k`` of ``bits[p]``) or outside ``first .. end`` are masked, and particles with no spring
in slot ``k`` outside any run are skipped (their term is exactly zero). Each particle's sum runs
over the slots in order, one term per slot, whichever loop computes it. Indices are unsigned so
numba emits no negative-index wraparound (which blocks SIMD). The loop is
:func:`_block_springs`, inlined into each kernel at numba IR level. It is a module global, not a
closure variable, so that a kernel's closure holds only constants: numba's cache key includes
the closure, and a function object in it would make every process recompile. Its flags are the
kernel's compile-time constants, so the disabled branches fold away.
"""


@njit(inline="always")
def _block_springs(X, V, run_ptr, runs, off, mode, bits, slot_rest, rest_tab, kscale_tab, k, b,
                   blk, s, n, f, TABLE, DAMP, FT, ZERO, ONE, TINY):  # fmt: skip
    """The spring (+ damping) forces of block ``blk`` (particles ``s .. s + n``) into ``f``.

    The lane arithmetic is written out twice, in the block loop and in the run loop: an inlined
    helper function for it stops LLVM vectorising either loop."""
    for i in range(n):
        f[0, i] = ZERO
        f[1, i] = ZERO
        f[2, i] = ZERO
    K = slot_rest.shape[0]
    for kk in range(K):
        L0 = slot_rest[kk]
        if mode[blk, kk] != 0:
            # the whole block: one loop at the slot's offset
            o = off[kk]
            for i in range(n):
                p = np.uintp(s + i)
                j = np.uintp(s + i + o)
                dx = X[0, j] - X[0, p]
                dy = X[1, j] - X[1, p]
                dz = X[2, j] - X[2, p]
                inv_l = ONE / np.sqrt(max(dx * dx + dy * dy + dz * dz, TINY))
                if TABLE:
                    fs = k * kscale_tab[kk, p] * (ONE - rest_tab[kk, p] * inv_l)
                else:
                    fs = k * (ONE - L0 * inv_l)
                if DAMP:
                    dvx = V[0, j] - V[0, p]
                    dvy = V[1, j] - V[1, p]
                    dvz = V[2, j] - V[2, p]
                    fs += b * (dvx * dx + dvy * dy + dvz * dz) * inv_l * inv_l
                fs *= FT((bits[p] >> kk) & 1)
                f[0, i] += fs * dx
                f[1, i] += fs * dy
                f[2, i] += fs * dz
            continue
        for r in range(run_ptr[blk * K + kk], run_ptr[blk * K + kk + 1]):
            i0 = np.int64(runs[r, 0])
            i1 = i0 + np.int64(runs[r, 1])
            o = np.int64(runs[r, 2])
            lo = np.int64(runs[r, 3])  # the run's springs; i0 .. i1 is widened to vectors
            hi = np.int64(runs[r, 4])
            for i in range(i0, i1):
                q = np.uintp(i)
                p = np.uintp(s + i)
                j = np.uintp(s + i + o)
                dx = X[0, j] - X[0, p]
                dy = X[1, j] - X[1, p]
                dz = X[2, j] - X[2, p]
                inv_l = ONE / np.sqrt(max(dx * dx + dy * dy + dz * dz, TINY))
                if TABLE:
                    fs = k * kscale_tab[kk, p] * (ONE - rest_tab[kk, p] * inv_l)
                else:
                    fs = k * (ONE - L0 * inv_l)
                if DAMP:
                    dvx = V[0, j] - V[0, p]
                    dvy = V[1, j] - V[1, p]
                    dvz = V[2, j] - V[2, p]
                    fs += b * (dvx * dx + dvy * dy + dvz * dz) * inv_l * inv_l
                has = (bits[p] >> kk) & 1
                if i < lo or i >= hi:
                    has = 0
                fs *= FT(has)
                f[0, q] += fs * dx
                f[1, q] += fs * dy
                f[2, q] += fs * dz


@functools.cache
def explicit_step_kernel(scheme: str, effects: Effects, dtype_name: str, parallel: bool):
    """A compiled fused step (forces + update) for ``scheme`` in ``{"euler", "verlet"}``.

    Signature of the returned kernel::

        kernel(X, V, Xp, run_ptr, runs, off, mode, bits, slot_rest, rest_tab, kscale_tab, frozen,
               fext, c, scratch, Xo, Vo, Xpo, nsub)

    ``X, V, Xp (3, P)`` [m, m/s, m] in; ``Xo, Vo, Xpo (3, P)`` out (must not alias the inputs);
    the topology ``run_ptr .. kscale_tab`` is :attr:`Model.topology` (see ``_SPRING_LOOP_DOC``):
    ``slot_rest (K,)`` [m]; ``rest_tab, kscale_tab (K, P)`` used only when ``effects.table``;
    ``frozen (P,) uint8``; ``fext (3, P)`` [N]; ``c (C_COUNT,)`` coefficients;
    ``scratch (nblocks, 3, BLOCK)`` force accumulators.
    """
    DAMP, GRAV, GF, LF, FLOOR, FROZEN, DRAG, CLAMP, TABLE = effects
    VERLET = scheme == "verlet"
    ZERO, ONE, TWO, TINY = _consts(dtype_name)
    BL = BLOCK
    PAR = parallel

    FT = np.dtype(dtype_name).type

    @njit(parallel=PAR, fastmath=True, cache=True, nogil=True, error_model="numpy")
    def kernel(
        XA, VA, XpA, run_ptr, runs, off, mode, bits, slot_rest, rest_tab, kscale_tab, frozen, fext,
        c, scratch, XB, VB, XpB, nsub,
    ):  # fmt: skip
        _par = PAR  # referenced so that the closure (numba's cache key) differs per variant
        P = XA.shape[1]
        k = c[C_K]
        b = c[C_B]
        inv_m = c[C_INV_M]
        h = c[C_H]
        nblk = (P + BL - 1) // BL
        for it in range(nsub):
            # double buffering: even substeps read A and write B, odd ones the reverse
            if it % 2 == 0:
                X, V, Xp, Xo, Vo, Xpo = XA, VA, XpA, XB, VB, XpB
            else:
                X, V, Xp, Xo, Vo, Xpo = XB, VB, XpB, XA, VA, XpA
            for blk in prange(nblk):
                s = blk * BL
                n = min(BL, P - s)
                f = scratch[blk]
                # spring (+ damping) forces of this block, see _SPRING_LOOP_DOC
                _block_springs(X, V, run_ptr, runs, off, mode, bits, slot_rest, rest_tab,
                               kscale_tab, k, b, blk, s, n, f, TABLE, DAMP, FT, ZERO, ONE,
                               TINY)  # fmt: skip
                for i in range(n):
                    p = np.uintp(s + i)
                    if FROZEN:
                        if frozen[p]:
                            for a in range(3):
                                Xo[a, p] = X[a, p]
                                Vo[a, p] = ZERO
                                if VERLET:
                                    Xpo[a, p] = X[a, p]
                            continue
                    fx = f[0, i]
                    fy = f[1, i]
                    fz = f[2, i]
                    if LF:
                        fx += fext[0, p]
                        fy += fext[1, p]
                        fz += fext[2, p]
                    if GF:
                        fx += c[C_FX]
                        fy += c[C_FY]
                        fz += c[C_FZ]
                    ax = fx * inv_m
                    ay = fy * inv_m
                    az = fz * inv_m
                    if GRAV:
                        ax += c[C_GX]
                        ay += c[C_GY]
                        az += c[C_GZ]
                    x0 = X[0, p]
                    y0 = X[1, p]
                    z0 = X[2, p]
                    if VERLET:
                        # thesis form: x+ = (2 - f) x - (1 - f) x- + a h^2
                        if DRAG:
                            dr = c[C_DRAG] * inv_m
                            ax -= dr * V[0, p]
                            ay -= dr * V[1, p]
                            az -= dr * V[2, p]
                        keep = ONE - c[C_VERLET_F]
                        h2 = h * h
                        x = x0 + keep * (x0 - Xp[0, p]) + ax * h2
                        y = y0 + keep * (y0 - Xp[1, p]) + ay * h2
                        z = z0 + keep * (z0 - Xp[2, p]) + az * h2
                        vx = (x - x0) / h
                        vy = (y - y0) / h
                        vz = (z - z0) / h
                    else:
                        vx = V[0, p] + h * ax
                        vy = V[1, p] + h * ay
                        vz = V[2, p] + h * az
                        if DRAG:
                            # implicit in the drag term: unconditionally stable
                            dfac = ONE / (ONE + c[C_DRAG] * inv_m * h)
                            vx *= dfac
                            vy *= dfac
                            vz *= dfac
                    if CLAMP:
                        vmax = c[C_VMAX]
                        sp2 = vx * vx + vy * vy + vz * vz
                        if sp2 > vmax * vmax:
                            sc = vmax / np.sqrt(sp2)
                            vx *= sc
                            vy *= sc
                            vz *= sc
                            if VERLET:
                                x = x0 + vx * h
                                y = y0 + vy * h
                                z = z0 + vz * h
                    if not VERLET:
                        x = x0 + h * vx
                        y = y0 + h * vy
                        z = z0 + h * vz
                    if VERLET:
                        xpx = x0
                        xpy = y0
                        xpz = z0
                    if FLOOR:
                        fy0 = c[C_FLOOR_Y]
                        if y < fy0:
                            y = fy0
                            vn = vy
                            if vn < ZERO:
                                e = c[C_FLOOR_E]
                                vy = -e * vn
                                # Coulomb: the tangential speed drops by mu * normal impulse / m
                                vt = np.sqrt(vx * vx + vz * vz)
                                dvt = c[C_FLOOR_MU] * (ONE + e) * (-vn)
                                if vt > dvt:
                                    sc = (vt - dvt) / vt
                                else:
                                    sc = ZERO
                                vx *= sc
                                vz *= sc
                                x = x0 + h * vx
                                z = z0 + h * vz
                            elif vy < ZERO:
                                vy = ZERO
                            if VERLET:
                                # encode the post-contact velocity in the previous position
                                xpx = x - vx * h
                                xpy = y - vy * h
                                xpz = z - vz * h
                    Xo[0, p] = x
                    Xo[1, p] = y
                    Xo[2, p] = z
                    Vo[0, p] = vx
                    Vo[1, p] = vy
                    Vo[2, p] = vz
                    if VERLET:
                        Xpo[0, p] = xpx
                        Xpo[1, p] = xpy
                        Xpo[2, p] = xpz

    return kernel


@functools.cache
def acceleration_kernel(effects: Effects, dtype_name: str, parallel: bool):
    """A compiled ``a(x, v)`` [m/s²] (springs, damping, gravity, forces, drag; no floor).

    ``kernel(X, V, *topology, frozen, fext, c, scratch, A)`` writes
    ``A (3, P)``; frozen particles get zero acceleration.
    """
    DAMP, GRAV, GF, LF, _FLOOR, FROZEN, DRAG, _CLAMP, TABLE = effects
    ZERO, ONE, TWO, TINY = _consts(dtype_name)
    BL = BLOCK
    PAR = parallel

    FT = np.dtype(dtype_name).type

    @njit(parallel=PAR, fastmath=True, cache=True, nogil=True, error_model="numpy")
    def kernel(
        X, V, run_ptr, runs, off, mode, bits, slot_rest, rest_tab, kscale_tab, frozen, fext, c,
        scratch, A,
    ):  # fmt: skip
        _par = PAR  # referenced so that the closure (numba's cache key) differs per variant
        P = X.shape[1]
        k = c[C_K]
        b = c[C_B]
        inv_m = c[C_INV_M]
        nblk = (P + BL - 1) // BL
        for blk in prange(nblk):
            s = blk * BL
            n = min(BL, P - s)
            f = scratch[blk]
            # spring (+ damping) forces of this block, see _SPRING_LOOP_DOC
            _block_springs(X, V, run_ptr, runs, off, mode, bits, slot_rest, rest_tab, kscale_tab,
                           k, b, blk, s, n, f, TABLE, DAMP, FT, ZERO, ONE, TINY)  # fmt: skip
            for i in range(n):
                A[0, s + i] = f[0, i]
                A[1, s + i] = f[1, i]
                A[2, s + i] = f[2, i]
            for i in range(n):
                p = s + i
                if FROZEN:
                    if frozen[p]:
                        A[0, p] = ZERO
                        A[1, p] = ZERO
                        A[2, p] = ZERO
                        continue
                fx = A[0, p]
                fy = A[1, p]
                fz = A[2, p]
                if LF:
                    fx += fext[0, p]
                    fy += fext[1, p]
                    fz += fext[2, p]
                if GF:
                    fx += c[C_FX]
                    fy += c[C_FY]
                    fz += c[C_FZ]
                if DRAG:
                    fx -= c[C_DRAG] * V[0, p]
                    fy -= c[C_DRAG] * V[1, p]
                    fz -= c[C_DRAG] * V[2, p]
                ax = fx * inv_m
                ay = fy * inv_m
                az = fz * inv_m
                if GRAV:
                    ax += c[C_GX]
                    ay += c[C_GY]
                    az += c[C_GZ]
                A[0, p] = ax
                A[1, p] = ay
                A[2, p] = az

    return kernel


@njit(cache=True, nogil=True)
def project_floor(X, V, frozen, floor_y, mu, restitution):
    """Floor contact as a projection after a step (rk4, implicit): same rule as the fused kernel."""
    P = X.shape[1]
    for p in range(P):
        if frozen[p]:
            continue
        if X[1, p] < floor_y:
            X[1, p] = floor_y
            vn = V[1, p]
            if vn < 0:
                V[1, p] = -restitution * vn
                vt = np.sqrt(V[0, p] ** 2 + V[2, p] ** 2)
                dvt = mu * (1 + restitution) * (-vn)
                sc = (vt - dvt) / vt if vt > dvt else 0.0
                V[0, p] *= sc
                V[2, p] *= sc


@njit(cache=True, nogil=True)
def floor_contacts(X, frozen, floor_y, contact):
    """``contact (P,) bool``: the movable particles on (or below) the floor at a step's start."""
    for p in range(X.shape[1]):
        contact[p] = (not frozen[p]) and X[1, p] <= floor_y


@njit(cache=True, nogil=True)
def floor_stage(V, A, D, contact, mu, h):
    """Floor contact inside one Runge-Kutta stage (``rk4``), as a unilateral constraint.

    For each particle of ``contact`` that presses into the floor (stage velocity ``V_y <= 0``):
    its position derivative ``D`` gets no normal component, and the floor supplies the normal
    acceleration ``n = -A_y`` when ``A_y < 0`` (``A_y = 0``), so the floor does no work (it acts
    only while the normal velocity is zero). Coulomb friction: the tangential velocity the stage
    predicts, ``w = v_t + h a_t``, shrinks by at most ``mu h n`` (never reverses), written back as
    the tangential acceleration; at rest it cancels any tangential pull inside the cone.
    Everything else: ``D = V``, ``A`` unchanged. ``A`` is modified in place."""
    P = V.shape[1]
    for p in range(P):
        D[0, p] = V[0, p]
        D[1, p] = V[1, p]
        D[2, p] = V[2, p]
        if not contact[p] or V[1, p] > 0:
            continue
        D[1, p] = 0
        ay = A[1, p]
        if ay >= 0:
            continue
        A[1, p] = 0
        wx = V[0, p] + h * A[0, p]
        wz = V[2, p] + h * A[2, p]
        w = np.sqrt(wx * wx + wz * wz)
        dw = mu * h * (-ay)
        sc = (w - dw) / w if w > dw else 0.0
        A[0, p] = (sc * wx - V[0, p]) / h
        A[2, p] = (sc * wz - V[2, p]) / h


@njit(cache=True, nogil=True)
def clamp_speed(V, frozen, vmax):
    """Scale every velocity down to at most ``vmax`` [m/s] (in place)."""
    P = V.shape[1]
    for p in range(P):
        sp2 = V[0, p] ** 2 + V[1, p] ** 2 + V[2, p] ** 2
        if sp2 > vmax * vmax:
            sc = vmax / np.sqrt(sp2)
            V[0, p] *= sc
            V[1, p] *= sc
            V[2, p] *= sc


@njit(cache=True, nogil=True)
def check_state(X, V, limit):
    """0 when every entry of ``X, V (3, P)`` is finite and ``|x| <= limit`` [m]; 1 for a
    non-finite value, 2 for a diverged coordinate. Serial on purpose: one cheap pass per frame
    that must not wake a second thread (tail latency on a shared machine)."""
    P = X.shape[1]
    worst = 0.0
    for p in range(P):
        s = X[0, p] + X[1, p] + X[2, p] + V[0, p] + V[1, p] + V[2, p]
        if not np.isfinite(s):
            return 1
        for a in range(3):
            worst = max(worst, abs(X[a, p]))
    return 2 if worst > limit else 0


@njit(cache=True, nogil=True)
def max_speed_kernel(V):
    """The largest particle speed [m/s]."""
    P = V.shape[1]
    m = 0.0
    for p in range(P):
        s = V[0, p] ** 2 + V[1, p] ** 2 + V[2, p] ** 2
        m = max(m, s)
    return np.sqrt(m)


@njit(cache=True, nogil=True)
def spring_lengths(X, springs, out):
    """Current length [m] of every spring ``springs (S, 2)`` into ``out (S,)``."""
    for s in range(springs.shape[0]):
        i = springs[s, 0]
        j = springs[s, 1]
        d2 = 0.0
        for a in range(3):
            d = X[a, j] - X[a, i]
            d2 += d * d
        out[s] = np.sqrt(d2)


# ---------------------------------------------------------------------------------------------
# Backward Euler (Baraff & Witkin 1998), matrix-free preconditioned conjugate gradients.
#   (M + h B + h^2 K) dv = h (f + h (df/dx) v),  v+ = v + dv,  x+ = x + h v+
# with, per spring along unit u with length l and rest length L,
#   K_ij = k [u u^T + max(0, 1 - L/l) (I - u u^T)]  (clamped: positive semi-definite),
#   B_ij = b u u^T, and (A y)_i = m y_i + sum_j (h B_ij + h^2 K_ij)(y_i - y_j) (+ h c_drag y_i).
# Frozen particles are constrained (dv = 0) by filtering the residual.


@njit(cache=True, nogil=True)
def be_constraints(X, V, A, frozen, h, floor_on, floor_y, free, DV, contact_vn):
    """Constraint filter and prescribed ``DV`` for the implicit step.

    Frozen particles: all three axes fixed (``DV = -v``). Floor contact (``y <= floor_y`` and the
    free motion ``v_y + h a_y`` heading down): ``v+_y = 0``; ``contact_vn (P,)`` records that
    normal velocity [m/s] (< 0; 0 = no contact) for :func:`be_friction_constraints`.
    """
    P = X.shape[1]
    for p in range(P):
        contact_vn[p] = 0.0
        for a in range(3):
            free[a, p] = 1.0
            DV[a, p] = 0.0
        if frozen[p]:
            for a in range(3):
                free[a, p] = 0.0
                DV[a, p] = -V[a, p]
            continue
        if floor_on and X[1, p] <= floor_y + 1e-9:
            vn = V[1, p] + h * A[1, p]
            if vn <= 0.0:
                free[1, p] = 0.0
                DV[1, p] = -V[1, p]
                contact_vn[p] = min(vn, -1e-300)


@njit(cache=True, nogil=True)
def be_new_contacts(X, V, DV, free, h, floor_y, contact_vn):
    """After a solve: fix the y axis of every free particle that would end below the floor so
    that it lands on it (``DV_y = (floor_y - y) / h - v_y``); ``contact_vn`` gets the normal
    velocity the floor removes. Returns how many were added."""
    P = X.shape[1]
    added = 0
    for p in range(P):
        if free[1, p] == 0.0:
            continue
        vy = V[1, p] + DV[1, p]
        if X[1, p] + h * vy < floor_y:
            land = (floor_y - X[1, p]) / h
            free[1, p] = 0.0
            DV[1, p] = land - V[1, p]
            contact_vn[p] = min(vy - land, -1e-300)
            added += 1
    return added


@njit(cache=True, nogil=True)
def be_friction_forces(V, DV, free, contact_vn, mu, mass, h, F, FR):
    """Coulomb friction on floor contacts, from the frictionless solution ``v* = V + DV``: a
    kinetic friction force ``mu N`` against ``v*_t`` (``N = m |vn| / h``, the normal force that
    removed ``vn``) is added to ``F`` and recorded in ``FR (3, P)`` [N] for a re-solve. A contact
    with no tangential motion sticks (``v+_t = 0``, a constraint). Returns the contact count."""
    P = V.shape[1]
    n = 0
    for p in range(P):
        FR[0, p] = 0.0
        FR[1, p] = 0.0
        FR[2, p] = 0.0
        vn = contact_vn[p]
        if vn >= 0.0 or free[0, p] == 0.0:
            continue
        tx = V[0, p] + DV[0, p]
        tz = V[2, p] + DV[2, p]
        vt = np.sqrt(tx * tx + tz * tz)
        n += 1
        if vt < 1e-12:
            free[0, p] = 0.0
            free[2, p] = 0.0
            DV[0, p] = -V[0, p]
            DV[2, p] = -V[2, p]
            continue
        fmag = mu * mass * (-vn) / h
        FR[0, p] = -fmag * tx / vt
        FR[2, p] = -fmag * tz / vt
        F[0, p] += FR[0, p]
        F[2, p] += FR[2, p]
    return n


@njit(cache=True, nogil=True)
def be_stick_reversed(V, DV, free, F, FR):
    """Contacts whose tangential velocity the friction force reversed stick instead
    (``v+_t = 0`` constraint, friction force withdrawn). Returns how many."""
    P = V.shape[1]
    n = 0
    for p in range(P):
        if FR[0, p] == 0.0 and FR[2, p] == 0.0:
            continue
        tx = V[0, p] + DV[0, p]
        tz = V[2, p] + DV[2, p]
        # friction points against the frictionless motion; moving along it means reversed
        if tx * FR[0, p] + tz * FR[2, p] > 0.0:
            F[0, p] -= FR[0, p]
            F[2, p] -= FR[2, p]
            FR[0, p] = 0.0
            FR[2, p] = 0.0
            free[0, p] = 0.0
            free[2, p] = 0.0
            DV[0, p] = -V[0, p]
            DV[2, p] = -V[2, p]
            n += 1
    return n


@functools.cache
def be_solver(parallel: bool):
    """The backward-Euler PCG solve, one compiled function (serial or parallel loops inline).

    ``solve(X, V, F, nbr, slot_rest, rest_tab, kscale_tab, use_table, free, k, b, m, h, drag,
    rtol, max_iter, DV, D, R, Z, Pd, AP) -> iterations``, all float64:
    ``X, V (3, P)`` [m, m/s]; ``F (3, P)`` forces at (x, v) [N]; ``free (3, P)`` the filter
    (1 free, 0 constrained: that entry of ``DV`` keeps its initial value); ``DV (3, P)`` initial
    guess in, velocity change [m/s] out; ``D, R, Z, Pd, AP (3, P)`` work. The matrix is never
    stored: each product re-evaluates the spring axes from ``X`` (no (K, P) tables).
    Converged when ``r.z <= rtol^2 b.D^-1.b`` (preconditioned residual relative to the
    right-hand side, so a good initial guess converges in fewer iterations, possibly none).
    """
    PAR = parallel

    @njit(parallel=PAR, fastmath=True, cache=True, nogil=True, error_model="numpy")
    def solve(X, V, F, nbr, slot_rest, rest_tab, kscale_tab, use_table, free, k, b, m, h, drag,
              rtol, max_iter, DV, D, R, Z, Pd, AP):  # fmt: skip
        _par = PAR  # referenced so that the closure (numba's cache key) differs per variant
        P = X.shape[1]
        K = nbr.shape[0]
        md = m + h * drag
        # 1. per spring end, (h B + h^2 K) = ca u u^T + ci I: the Jacobi diagonal D and the
        #    right-hand side R = h (f - h K v)
        for p in prange(P):
            dxx = md
            dyy = md
            dzz = md
            kvx = 0.0
            kvy = 0.0
            kvz = 0.0
            for kk in range(K):
                j = nbr[kk, p]
                if j == p:
                    continue
                dx = X[0, j] - X[0, p]
                dy = X[1, j] - X[1, p]
                dz = X[2, j] - X[2, p]
                l = np.sqrt(dx * dx + dy * dy + dz * dz)
                if l <= 0.0:
                    continue
                ux = dx / l
                uy = dy / l
                uz = dz / l
                if use_table:
                    ks = k * kscale_tab[kk, p]
                    L = rest_tab[kk, p]
                else:
                    ks = k
                    L = slot_rest[kk]
                alpha = max(0.0, 1.0 - L / l)
                ca = h * b + h * h * ks * (1.0 - alpha)
                ci = h * h * ks * alpha
                dxx += ca * ux * ux + ci
                dyy += ca * uy * uy + ci
                dzz += ca * uz * uz + ci
                wx = V[0, p] - V[0, j]
                wy = V[1, p] - V[1, j]
                wz = V[2, p] - V[2, j]
                uw = ux * wx + uy * wy + uz * wz
                ka = ks * (1.0 - alpha)
                kvx += ka * uw * ux + ks * alpha * wx
                kvy += ka * uw * uy + ks * alpha * wy
                kvz += ka * uw * uz + ks * alpha * wz
            D[0, p] = dxx
            D[1, p] = dyy
            D[2, p] = dzz
            R[0, p] = h * (F[0, p] - h * kvx)
            R[1, p] = h * (F[1, p] - h * kvy)
            R[2, p] = h * (F[2, p] - h * kvz)
        rb = 0.0
        for p in prange(P):
            for a in range(3):
                rb += R[a, p] * R[a, p] * free[a, p] / D[a, p]
        it = 0
        first = True
        rz0 = max(rb, 1e-300)  # convergence is relative to the right-hand side
        rz = 0.0
        # 2. filtered PCG; iteration -1 computes r0 = S (b - A dv0)
        while True:
            Y = DV if first else Pd
            for p in prange(P):
                ox = md * Y[0, p]
                oy = md * Y[1, p]
                oz = md * Y[2, p]
                for kk in range(K):
                    j = nbr[kk, p]
                    if j == p:
                        continue
                    dx = X[0, j] - X[0, p]
                    dy = X[1, j] - X[1, p]
                    dz = X[2, j] - X[2, p]
                    l2 = dx * dx + dy * dy + dz * dz
                    if l2 <= 0.0:
                        continue
                    inv_l = 1.0 / np.sqrt(l2)
                    ux = dx * inv_l
                    uy = dy * inv_l
                    uz = dz * inv_l
                    if use_table:
                        ks = k * kscale_tab[kk, p]
                        L = rest_tab[kk, p]
                    else:
                        ks = k
                        L = slot_rest[kk]
                    alpha = max(0.0, 1.0 - L * inv_l)
                    wx = Y[0, p] - Y[0, j]
                    wy = Y[1, p] - Y[1, j]
                    wz = Y[2, p] - Y[2, j]
                    cu = (h * b + h * h * ks * (1.0 - alpha)) * (ux * wx + uy * wy + uz * wz)
                    ci = h * h * ks * alpha
                    ox += cu * ux + ci * wx
                    oy += cu * uy + ci * wy
                    oz += cu * uz + ci * wz
                AP[0, p] = ox * free[0, p]
                AP[1, p] = oy * free[1, p]
                AP[2, p] = oz * free[2, p]
            if first:
                first = False
                acc = 0.0
                for p in prange(P):
                    for a in range(3):
                        r = (R[a, p] - AP[a, p]) * free[a, p]
                        R[a, p] = r
                        z = r / D[a, p]
                        Z[a, p] = z
                        Pd[a, p] = z
                        acc += r * z
                rz = acc
                if rz <= rtol * rtol * rz0 or rz <= 1e-300:
                    break
                continue
            pap = 0.0
            for p in prange(P):
                pap += Pd[0, p] * AP[0, p] + Pd[1, p] * AP[1, p] + Pd[2, p] * AP[2, p]
            if pap <= 0.0:
                break
            alpha = rz / pap
            acc = 0.0
            for p in prange(P):
                for a in range(3):
                    DV[a, p] += alpha * Pd[a, p]
                    r = R[a, p] - alpha * AP[a, p]
                    R[a, p] = r
                    z = r / D[a, p]
                    Z[a, p] = z
                    acc += r * z
            it += 1
            if acc <= rtol * rtol * rz0 or it >= max_iter:
                break
            beta = acc / rz
            rz = acc
            for p in prange(P):
                for a in range(3):
                    Pd[a, p] = Z[a, p] + beta * Pd[a, p]
        return it

    return solve


@njit(fastmath=True, cache=True, nogil=True, error_model="numpy")
def be_solve_springs(X, V, F, springs, rest, kscale, free, k, b, m, h, drag, rtol, max_iter,
                     DV, D, R, Z, Pd, AP, U, CA, CI):  # fmt: skip
    """Serial backward-Euler PCG over the spring list (each spring once, scattered to both ends).

    Same system, filter and convergence rule as :func:`be_solver`, but the spring axes ``U (S, 3)``
    and coefficients ``CA, CI (S,)`` are evaluated once per solve, so a product costs ~20 flops
    per spring instead of a square root and a division per spring end (4x faster at 13^3).
    ``springs (S, 2) int32``, ``rest (S,)`` [m], ``kscale (S,)``; other arguments as there.
    """
    P = X.shape[1]
    S = springs.shape[0]
    md = m + h * drag
    for p in range(P):
        for a in range(3):
            D[a, p] = md
            AP[a, p] = 0.0  # K v accumulator for the right-hand side
    for q in range(S):
        i = springs[q, 0]
        j = springs[q, 1]
        dx = X[0, j] - X[0, i]
        dy = X[1, j] - X[1, i]
        dz = X[2, j] - X[2, i]
        l2 = dx * dx + dy * dy + dz * dz
        if l2 <= 0.0:
            U[q, 0] = 0.0
            U[q, 1] = 0.0
            U[q, 2] = 0.0
            CA[q] = 0.0
            CI[q] = 0.0
            continue
        inv_l = 1.0 / np.sqrt(l2)
        ux = dx * inv_l
        uy = dy * inv_l
        uz = dz * inv_l
        ks = k * kscale[q]
        alpha = max(0.0, 1.0 - rest[q] * inv_l)
        ca = h * b + h * h * ks * (1.0 - alpha)
        ci = h * h * ks * alpha
        U[q, 0] = ux
        U[q, 1] = uy
        U[q, 2] = uz
        CA[q] = ca
        CI[q] = ci
        dd0 = ca * ux * ux + ci
        dd1 = ca * uy * uy + ci
        dd2 = ca * uz * uz + ci
        D[0, i] += dd0
        D[1, i] += dd1
        D[2, i] += dd2
        D[0, j] += dd0
        D[1, j] += dd1
        D[2, j] += dd2
        wx = V[0, i] - V[0, j]
        wy = V[1, i] - V[1, j]
        wz = V[2, i] - V[2, j]
        kuw = ks * (1.0 - alpha) * (ux * wx + uy * wy + uz * wz)
        ka = ks * alpha
        tx = kuw * ux + ka * wx
        ty = kuw * uy + ka * wy
        tz = kuw * uz + ka * wz
        AP[0, i] += tx
        AP[1, i] += ty
        AP[2, i] += tz
        AP[0, j] -= tx
        AP[1, j] -= ty
        AP[2, j] -= tz
    rb = 0.0
    for p in range(P):
        for a in range(3):
            r = h * (F[a, p] - h * AP[a, p])
            R[a, p] = r
            rb += r * r * free[a, p] / D[a, p]
    it = 0
    rz0 = max(rb, 1e-300)  # convergence is relative to the right-hand side
    rz = 0.0
    first = True
    while True:
        Y = DV if first else Pd
        for p in range(P):
            for a in range(3):
                AP[a, p] = md * Y[a, p]
        for q in range(S):
            i = springs[q, 0]
            j = springs[q, 1]
            wx = Y[0, i] - Y[0, j]
            wy = Y[1, i] - Y[1, j]
            wz = Y[2, i] - Y[2, j]
            ux = U[q, 0]
            uy = U[q, 1]
            uz = U[q, 2]
            cu = CA[q] * (ux * wx + uy * wy + uz * wz)
            ci = CI[q]
            tx = cu * ux + ci * wx
            ty = cu * uy + ci * wy
            tz = cu * uz + ci * wz
            AP[0, i] += tx
            AP[1, i] += ty
            AP[2, i] += tz
            AP[0, j] -= tx
            AP[1, j] -= ty
            AP[2, j] -= tz
        if first:
            first = False
            acc = 0.0
            for p in range(P):
                for a in range(3):
                    r = (R[a, p] - AP[a, p] * free[a, p]) * free[a, p]
                    R[a, p] = r
                    z = r / D[a, p]
                    Z[a, p] = z
                    Pd[a, p] = z
                    acc += r * z
            rz = acc
            if rz <= rtol * rtol * rz0 or rz <= 1e-300:
                break
            continue
        pap = 0.0
        for p in range(P):
            for a in range(3):
                ap = AP[a, p] * free[a, p]
                AP[a, p] = ap
                pap += Pd[a, p] * ap
        if pap <= 0.0:
            break
        alpha = rz / pap
        acc = 0.0
        for p in range(P):
            for a in range(3):
                DV[a, p] += alpha * Pd[a, p]
                r = R[a, p] - alpha * AP[a, p]
                R[a, p] = r
                z = r / D[a, p]
                Z[a, p] = z
                acc += r * z
        it += 1
        if acc <= rtol * rtol * rz0 or it >= max_iter:
            break
        beta = acc / rz
        rz = acc
        for p in range(P):
            for a in range(3):
                Pd[a, p] = Z[a, p] + beta * Pd[a, p]
    return it


def numba_threads() -> int:
    """How many threads the parallel kernels use."""
    return numba.get_num_threads()
