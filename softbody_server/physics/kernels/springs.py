"""The spring loop, written once: spring forces gathered per particle, and ``a(x, v)``.

Layout (struct of arrays, chosen for SIMD): positions ``X (3, P)``, velocities ``V (3, P)``;
the neighbour of ``p`` along lattice direction (slot) ``k`` is read at a constant index offset
over a whole block or a run of particles (``_SPRING_LOOP_DOC``, ``physics.layout``), so every
body, carved mesh lattice or full block, is stepped with contiguous SIMD loads.

Race freedom: every parallel loop runs over blocks of particles and writes only the particles
of its own block; each spring is evaluated from both of its ends (gather), so no two iterations
write the same element.

Effects are compile-time constants: the explicit solvers' fused step
(``physics.solvers.explicit.kernel``) and :func:`acceleration_kernel` are built once per set of
enabled effects (a closure whose flags numba folds), so a disabled effect is absent from the
machine code and leaves results bit-identical to a scene that never had it.

Scalars travel in one coefficient array ``c`` of the state's dtype (see ``C_*`` indices) so that
float32 kernels never promote to float64.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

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
    """The spring (+ damping) forces of block ``blk`` (particles ``s .. s + n``) into ``f``, a
    C-contiguous ``(3, BLOCK)`` block of the kernels' scratch (its rows are read at fixed
    distances from row 0, see below).

    The lane arithmetic is written out twice, in the block loop and in the run loop: an inlined
    helper function for it stops LLVM vectorising either loop."""
    for i in range(n):
        f[0, i] = ZERO
        f[1, i] = ZERO
        f[2, i] = ZERO
    # In the spring loops the three force rows are addressed from row 0, as f[0, q + a BLOCK] (f is
    # a C-contiguous (3, BLOCK) block of the scratch): their distances are then compile-time
    # constants and LLVM proves that the three store streams never overlap, instead of testing
    # it at run time before every run (f[a, q]'s row stride is a run-time value).
    B1 = np.uintp(BLOCK)
    B2 = np.uintp(2 * BLOCK)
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
                q = np.uintp(i)
                f[0, q] += fs * dx
                f[0, q + B1] += fs * dy
                f[0, q + B2] += fs * dz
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
                f[0, q + B1] += fs * dy
                f[0, q + B2] += fs * dz


@functools.cache
def acceleration_kernel(effects: Effects, dtype_name: str, parallel: bool):
    """A compiled ``a(x, v)`` [m/s²] (springs, damping, gravity, forces, drag; no floor).

    ``kernel(X, V, *topology, frozen, fext, c, scratch, A)`` writes
    ``A (3, P)``; frozen particles get zero acceleration.

    Its sum of the external forces and gravity is written out again in the explicit solvers'
    fused kernel (``solvers/explicit/kernel.py``) on purpose: an inline helper for it there
    changed the fused kernel's compiled arithmetic (see that kernel's docstring).

    Its array arguments are declared non-aliasing (``NOALIAS``, see the fused kernel's
    ``_noalias``): every caller passes an output ``A`` and a ``scratch`` of its own, and the other
    arrays are only read. Without it LLVM versions the spring loops with a run-time overlap test,
    which a mesh body pays before each of its constant-offset runs.
    """
    # imported here, not at the top: the fused kernel's module imports this one
    from softbody_server.physics.solvers.explicit.kernel import NOALIAS

    DAMP, GRAV, GF, LF, _FLOOR, FROZEN, DRAG, _CLAMP, TABLE = effects
    ZERO, ONE, TWO, TINY = _consts(dtype_name)
    BL = BLOCK
    PAR = parallel

    FT = np.dtype(dtype_name).type

    @njit(parallel=PAR, fastmath=True, cache=True, nogil=True, error_model="numpy", **NOALIAS)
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
