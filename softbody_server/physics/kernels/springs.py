"""The spring loop, written once: spring forces gathered per particle, and ``a(x, v)``.

Layout (struct of arrays, chosen for SIMD): positions ``X (3, P)``, velocities ``V (3, P)``;
the neighbour of ``p`` along lattice direction (slot) ``k`` is read at a constant index offset
over a whole block or a run of particles (``_SPRING_LOOP_DOC``, ``physics.layout``), so every
body, carved mesh lattice or full block, is stepped with contiguous SIMD loads, three slots per
loop.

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

from softbody_server.physics.layout import GLANES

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

The slots are taken in groups of three (``Model.slot_groups``, ``physics.layout``); each
(block, group) pair is cut into *runs* (rows ``run_ptr[blk * G + g] ..`` of ``runs``, each
``(loop start, loop length, first, end, offset of member 0, 1, 2)``): stretches ``first .. end``
of particles whose springs in each member slot share one offset (a full block in grid order is
one run per group; a carved lattice's offsets are constant along a grid row), each a contiguous
loop widened to whole SIMD vectors where that stays in bounds. Each lane computes one spring of
each member, the neighbours read with contiguous SIMD loads at ``p + offset``; a member without
the spring (bit ``k`` of ``bits[p]``) or a lane outside ``first .. end`` is masked (its term is
exactly zero), and the three terms are added to the particle's force together. Each particle's
sum runs over the groups in order, whichever run computes it, so it does not depend on how a
body's rows fall into blocks. Indices are unsigned so numba emits no negative-index wraparound
(which blocks SIMD). The loop is :func:`_block_springs`, inlined into each kernel at numba IR
level. It is a module global, not a closure variable, so that a kernel's closure holds only
constants: numba's cache key includes the closure, and a function object in it would make every
process recompile. Its flags are the kernel's compile-time constants, so the disabled branches
fold away.
"""


@njit(inline="always")
def _run_springs(X, V, bits, rest_tab, kscale_tab, k, b, s, i0, nch, W, lo, hi, offs, slots, f,
                 TABLE, DAMP, FT, ONE, TINY):  # fmt: skip
    """The springs of one run (``_SPRING_LOOP_DOC``) into ``f``: ``nch`` loops of ``W`` lanes
    from block-local particle ``i0``, lanes outside ``lo .. hi`` masked.

    The lane arithmetic is written out once per group member: with an inlined helper function
    for it (returning the term and its vector) the serial kernels (``parallel=False``, small
    bodies) were no longer vectorised: a 13^3 block took 0.178 against 0.024 ms per substep, while
    the parallel ones kept their speed."""
    # The three force rows are addressed from row 0, as f[0, q + a BLOCK] (f is a C-contiguous
    # (3, BLOCK) block of the scratch): their distances are then compile-time constants and LLVM
    # proves that the three store streams never overlap, instead of testing it at run time
    # before every run (f[a, q]'s row stride is a run-time value).
    B1 = np.uintp(BLOCK)
    B2 = np.uintp(2 * BLOCK)
    o0, o1, o2 = offs
    k0, k1, k2, b0, b1, b2, L0, L1, L2 = slots
    for c in range(nch):
        for ll in range(W):
            i = i0 + c * W + ll
            q = np.uintp(i)
            p = np.uintp(s + i)
            inr = FT((i >= lo) & (i < hi))
            bp = bits[p]
            x0 = X[0, p]
            y0 = X[1, p]
            z0 = X[2, p]
            if DAMP:
                u0 = V[0, p]
                v0 = V[1, p]
                w0 = V[2, p]
            # member 0
            j = np.uintp(s + i + o0)
            dx = X[0, j] - x0
            dy = X[1, j] - y0
            dz = X[2, j] - z0
            inv_l = ONE / np.sqrt(max(dx * dx + dy * dy + dz * dz, TINY))
            if TABLE:
                fs = k * kscale_tab[k0, p] * (ONE - rest_tab[k0, p] * inv_l)
            else:
                fs = k * (ONE - L0 * inv_l)
            if DAMP:
                fs += (b * ((V[0, j] - u0) * dx + (V[1, j] - v0) * dy + (V[2, j] - w0) * dz)
                       * inv_l * inv_l)  # fmt: skip
            fs *= inr * FT((bp >> b0) & 1)
            fx = fs * dx
            fy = fs * dy
            fz = fs * dz
            # member 1
            j = np.uintp(s + i + o1)
            dx = X[0, j] - x0
            dy = X[1, j] - y0
            dz = X[2, j] - z0
            inv_l = ONE / np.sqrt(max(dx * dx + dy * dy + dz * dz, TINY))
            if TABLE:
                fs = k * kscale_tab[k1, p] * (ONE - rest_tab[k1, p] * inv_l)
            else:
                fs = k * (ONE - L1 * inv_l)
            if DAMP:
                fs += (b * ((V[0, j] - u0) * dx + (V[1, j] - v0) * dy + (V[2, j] - w0) * dz)
                       * inv_l * inv_l)  # fmt: skip
            fs *= inr * FT((bp >> b1) & 1)
            fx += fs * dx
            fy += fs * dy
            fz += fs * dz
            # member 2
            j = np.uintp(s + i + o2)
            dx = X[0, j] - x0
            dy = X[1, j] - y0
            dz = X[2, j] - z0
            inv_l = ONE / np.sqrt(max(dx * dx + dy * dy + dz * dz, TINY))
            if TABLE:
                fs = k * kscale_tab[k2, p] * (ONE - rest_tab[k2, p] * inv_l)
            else:
                fs = k * (ONE - L2 * inv_l)
            if DAMP:
                fs += (b * ((V[0, j] - u0) * dx + (V[1, j] - v0) * dy + (V[2, j] - w0) * dz)
                       * inv_l * inv_l)  # fmt: skip
            fs *= inr * FT((bp >> b2) & 1)
            fx += fs * dx
            fy += fs * dy
            fz += fs * dz
            f[0, q] += fx
            f[0, q + B1] += fy
            f[0, q + B2] += fz


@njit(inline="always")
def _group_runs(X, V, run_ptr, runs, groups, bits, slot_rest, rest_tab, kscale_tab, k, b, blk, s,
                f, WHOLE, TABLE, DAMP, FT, ONE, TINY):  # fmt: skip
    """Every run of block ``blk`` into ``f``, group by group: as ``length / GLANES`` loops of
    exactly ``GLANES`` lanes (``WHOLE``: every run's loop is a multiple of ``GLANES``), else
    each as one loop of its own length."""
    G = groups.shape[0]
    for g in range(G):
        # the group's slots; a missing member (-1) reads slot 0's tables and bit 31 (never set)
        k0, k1, k2 = max(groups[g, 0], 0), max(groups[g, 1], 0), max(groups[g, 2], 0)
        b0, b1, b2 = groups[g, 0] & 31, groups[g, 1] & 31, groups[g, 2] & 31
        slots = (k0, k1, k2, b0, b1, b2, slot_rest[k0], slot_rest[k1], slot_rest[k2])
        for r in range(run_ptr[blk * G + g], run_ptr[blk * G + g + 1]):
            i0 = np.int64(runs[r, 0])
            w = np.int64(runs[r, 1])
            lo = np.int64(runs[r, 2])  # the run's springs; i0 .. i0 + w is widened to vectors
            hi = np.int64(runs[r, 3])
            offs = (np.int64(runs[r, 4]), np.int64(runs[r, 5]), np.int64(runs[r, 6]))
            if WHOLE:
                nch, W = w // GLANES, GLANES
            else:
                nch, W = 1, w
            _run_springs(X, V, bits, rest_tab, kscale_tab, k, b, s, i0, nch, W, lo, hi, offs,
                         slots, f, TABLE, DAMP, FT, ONE, TINY)  # fmt: skip


@njit(inline="always")
def _block_springs(X, V, run_ptr, runs, groups, bits, slot_rest, rest_tab, kscale_tab, k, b,
                   blk, s, n, f, TABLE, DAMP, FT, ZERO, ONE, TINY):  # fmt: skip
    """The spring (+ damping) forces of block ``blk`` (particles ``s .. s + n``) into ``f``, a
    C-contiguous ``(3, BLOCK)`` block of the kernels' scratch (its rows are read at fixed
    distances from row 0, see :func:`_run_springs`).

    In a block whose runs' loops are all multiples of ``GLANES`` (nearly every block:
    ``physics.layout`` widens them) each run is stepped as ``length / GLANES`` loops of exactly
    ``GLANES`` lanes: a constant trip count, which LLVM compiles to one 16-wide iteration with
    no remainder code, no trip-count checks and no epilogue dispatch (bunny at 40, one thread,
    fused kernel: about 3 ns less per run, 0.161 -> 0.147 ms per substep). A block with a run
    that cannot be widened (at the ends of the particle array, bodies of under 16 particles)
    takes each run as one loop of its own length, the loop it had before. The choice is per
    block, not per run: with both loops inside the run loop, the code of the second slowed the
    first (13^3 block 0.0150 -> 0.0175 ms per substep), and a run's lanes round alike in both
    (both are the same 16-wide arithmetic; only a remainder below 16 differs), so a particle's
    sum does not depend on which of them computed it."""
    for i in range(n):
        f[0, i] = ZERO
        f[1, i] = ZERO
        f[2, i] = ZERO
    G = groups.shape[0]
    odd = 0
    for r in range(run_ptr[blk * G], run_ptr[blk * G + G]):
        odd |= runs[r, 1] % GLANES
    if odd == 0:
        _group_runs(X, V, run_ptr, runs, groups, bits, slot_rest, rest_tab, kscale_tab, k, b,
                    blk, s, f, True, TABLE, DAMP, FT, ONE, TINY)  # fmt: skip
    else:
        _group_runs(X, V, run_ptr, runs, groups, bits, slot_rest, rest_tab, kscale_tab, k, b,
                    blk, s, f, False, TABLE, DAMP, FT, ONE, TINY)  # fmt: skip


@njit(inline="always")
def _block_springs_general(X, V, run_ptr, runs, groups, bits, slot_rest, rest_tab, kscale_tab, k,
                           b, blk, s, n, f, TABLE, DAMP, FT, ZERO, ONE, TINY):  # fmt: skip
    """:func:`_block_springs` with the general loop only: each run of block ``blk`` as one loop of
    its own length. The serial kernels (``parallel=False``, bodies under ``SERIAL_BELOW``
    particles) take it (:func:`general_loop`).

    The same bits as :func:`_block_springs`: a run whose loop is a multiple of ``GLANES`` goes
    through the same 16-wide vector arithmetic in both loops (only a remainder below 16 differs,
    and :func:`_block_springs` gives such a block this loop too): ``scripts/check_identical.py``,
    the goldens and ``tests/test_layout.py`` agree bit for bit. It is about 3 ns slower per
    run (:func:`_block_springs`), nothing on a body this small, and the kernel is compiled
    without the 16-lane loop's copy of :func:`_run_springs` (neither inlined, typed nor lowered;
    the choice is a compile-time branch in the kernel's own body, pruned before numba inlines):
    a cold compile of the serial fused step takes 5.3 instead of 9.1 s CPU (bunny 8,
    ``scripts/bench_compile.py --loops``), and most of the test suite's bodies are serial."""
    for i in range(n):
        f[0, i] = ZERO
        f[1, i] = ZERO
        f[2, i] = ZERO
    _group_runs(X, V, run_ptr, runs, groups, bits, slot_rest, rest_tab, kscale_tab, k, b, blk, s,
                f, False, TABLE, DAMP, FT, ONE, TINY)  # fmt: skip


def general_loop(parallel: bool, general: bool | None) -> bool:
    """Whether a kernel takes :func:`_block_springs_general` (only the general spring loop):
    ``general`` where given, else the serial kernels do."""
    return (not parallel) if general is None else bool(general)


@functools.cache
def acceleration_kernel(effects: Effects, dtype_name: str, parallel: bool,
                        general: bool | None = None):  # fmt: skip
    """A compiled ``a(x, v)`` [m/s²] (springs, damping, gravity, forces, drag; no floor).

    ``kernel(X, V, *topology, frozen, fext, c, scratch, A)`` writes
    ``A (3, P)``; frozen particles get zero acceleration. ``general``: only the general spring
    loop (:func:`_block_springs_general`, the same bits); default: in the serial kernels.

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
    GEN = general_loop(parallel, general)

    FT = np.dtype(dtype_name).type

    @njit(parallel=PAR, fastmath=True, cache=True, nogil=True, error_model="numpy", **NOALIAS)
    def kernel(
        X, V, run_ptr, runs, groups, bits, slot_rest, rest_tab, kscale_tab, frozen, fext, c,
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
            if GEN:
                _block_springs_general(X, V, run_ptr, runs, groups, bits, slot_rest, rest_tab,
                                       kscale_tab, k, b, blk, s, n, f, TABLE, DAMP, FT, ZERO,
                                       ONE, TINY)  # fmt: skip
            else:
                _block_springs(X, V, run_ptr, runs, groups, bits, slot_rest, rest_tab,
                               kscale_tab, k, b, blk, s, n, f, TABLE, DAMP, FT, ZERO, ONE,
                               TINY)  # fmt: skip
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
