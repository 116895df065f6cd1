"""Inversion recovery: a per-cell volume energy (the scene's ``[effects.volume]``, issue 12).

Springs keep lengths, not orientation: a lattice pushed through itself or folded flat can settle
in a tangled state that every spring tolerates. Each live cell therefore carries the energy

    E_c = kappa V0 / 2 (J - 1)^2,   J = det F,   F = D_s D_m^-1,

where ``D_s = sum_i x_i s_i^T`` over the cell's 8 corners with their corner signs
``s_i = (±1, ±1, ±1)`` (corner ``i = dx + 2 dy + 4 dz``), ``D_m`` the same sum at rest, and
``V0 = |det D_m| / 64`` the rest volume (``a^3`` for a cube of edge ``a``). ``F`` is the trilinear
cell's deformation gradient at its centre; ``J < 0`` is an inverted (mirrored) cell, ``J = 0`` a
flattened one. The forces are the energy's exact gradient,

    f_i = -kappa V0 (J - 1) cof(F) D_m^-T s_i,

so the hard cases' energy rule (E <= E0 + W) still holds; ``J`` is invariant under translations
and rotations, so the term exerts no net force or torque. An inverted cell is pushed through
``J = 0`` back to ``J = 1``, its rest orientation. ``F`` is taken at the centre only (one-point
quadrature), so hourglass (checkerboard) modes leave ``J`` unchanged: only the springs resist
them, and not always enough. A mirrored block can settle in a tangle in which every centre
``J`` is 0.87 .. 1.01 while 12-14 of its 64 cells are inverted at a corner (the determinant of
a corner's three edge vectors is negative), a stable state (``scripts/probe_recovery.py``
counts such endings over perturbed starts). Measured remedy, not built: a hourglass stiffness
``c/2 sum_a |gamma_a|^2`` over the cell's 4 hourglass vectors ``gamma_a = sum_i h_ai x_i``
(``h = s_x s_y, s_y s_z, s_x s_z, s_x s_y s_z``: zero for any affine map, so no force at rest or
under rotation) with ``8 c = 0.25 kappa a`` left 0 of 81 perturbed starts of the stiff one-step
case tangled (``8 c = 0.1 kappa a``: 10 of 31). Its corner forces are not odd under ``i -> 7 - i``,
so the table below would need 24 numbers a cell instead of 12 (48 gather loads instead of 24).

``kappa`` [Pa] is the scene's ``stiffness``; 0 chooses ``kappa = VOLUME_ALPHA k / a`` from the
spring stiffness ``k`` and the cell edge ``a``. Its largest eigenvalue contribution near rest is
at most ``12 kappa a`` per particle (Gershgorin over the 8 cells of a particle), which the
explicit step's stability limit adds to the springs' bound.

The kernel runs in two race-free passes: each live cell's gradient matrix ``G_c``, stored as
its products ``w_j = G_c s_j`` with the corner signs ``j = 0 .. 3`` (12 numbers; ``s_{7-j} =
-s_j``), then each particle gathers ``-G_c s_k`` from the (at most 8) cells of which it is
corner ``k`` (24 loads, against 72 for the 9 matrix entries: measured 1.36x -> 1.27x the spring
substep at 13^3), adding the external forces on the way. The cell pass needs no ``D_m^-1``:
``G_c = kappa V0 (J - 1) cof(D_s) / det D_m`` (:func:`_cell_row`), two numbers a cell. At
47^3 (float32, one thread, this Zen 5) the pass is bound by its arithmetic, not by memory:
keeping the ``w_j`` in a per-slab ring in L2 instead of a (12, P) table that goes through L3
measured slower (1.40x against 1.38x the spring substep). The cells are filed under their
corner-0 particle and walked in runs whose corners sit at constant index offsets, so the cell
pass reads positions along the particle order with no index table; the gather reads each
particle's cells at column offsets that are constant along segments of particles, so its loads
are SIMD loads too (``physics.volume_layout``). Both passes are compiled with non-aliasing
arrays: LLVM leaves them scalar otherwise. The explicit solvers run both passes
inside their fused step (``solvers.explicit.kernel``): the cell pass as one parallel loop, or
on one thread block by block just before each block's gather (the gradients are read back from
L2, not L3), and the gather in the block loop where the step adds the external forces (adding
into the spring forces there changed last bits). ``rk4`` calls :meth:`VolumeTerm.with_external`
in every stage. The implicit solvers treat the term inside
their solve, with the Gauss-Newton Hessian ``kappa V0 g g^T`` of each cell (``g = dJ/dx``,
:func:`volume_jacobians`; the dropped ``kappa V0 (J - 1) d^2J/dx^2`` is indefinite): in the
``implicit-euler`` PCG matrix, and in each ``vbd`` particle's 3x3 Newton step.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numba
import numpy as np
from numba import njit, prange

from softbody_server.geometry.mat3 import cofactor_columns
from softbody_server.physics.kernels.springs import BLOCK as GATHER_BLOCK
from softbody_server.physics.volume_layout import block_pieces, cell_layout, gather_layout

VOLUME_ALPHA = 2.0  # kappa a / k when the scene's stiffness is 0 (chosen by measurement)
EIGEN_BOUND = 8.0  # the term's largest eigenvalue: 4 kappa a at rest (exact), x2 margin for stretch


@njit(inline="always")
def cell_cofactor(c, X, cells, Minv, S, ZERO, ONE):
    """``(J - 1, C)`` of cell ``c`` at ``X``: ``F = D_s D_m^-1`` (``D_s = sum_i x_i s_i^T``
    over the corners ``cells[c]``, ``Minv[c] = D_m^-1``), ``J = det F`` and its cofactor matrix
    ``C = dJ/dF`` as ``c00, c01, c02, c10, .., c22`` (row-major). The per-cell arithmetic of
    the energy, the implicit solvers' Jacobians and ``vbd``'s local step, written once.
    ``S (8, 3)``: corner signs, ``ZERO`` and ``ONE`` in the arithmetic's dtype (a caller's
    literal or loaded value: fastmath folds and contracts the two differently, so each caller
    keeps what its arithmetic had)."""
    d00 = d01 = d02 = d10 = d11 = d12 = d20 = d21 = d22 = ZERO
    for i in range(8):
        p = cells[c, i]
        sx = S[i, 0]
        sy = S[i, 1]
        sz = S[i, 2]
        x0 = X[0, p]
        x1 = X[1, p]
        x2 = X[2, p]
        d00 += x0 * sx
        d01 += x0 * sy
        d02 += x0 * sz
        d10 += x1 * sx
        d11 += x1 * sy
        d12 += x1 * sz
        d20 += x2 * sx
        d21 += x2 * sy
        d22 += x2 * sz
    m = Minv[c]
    # F = D_s M
    f00 = d00 * m[0, 0] + d01 * m[1, 0] + d02 * m[2, 0]
    f01 = d00 * m[0, 1] + d01 * m[1, 1] + d02 * m[2, 1]
    f02 = d00 * m[0, 2] + d01 * m[1, 2] + d02 * m[2, 2]
    f10 = d10 * m[0, 0] + d11 * m[1, 0] + d12 * m[2, 0]
    f11 = d10 * m[0, 1] + d11 * m[1, 1] + d12 * m[2, 1]
    f12 = d10 * m[0, 2] + d11 * m[1, 2] + d12 * m[2, 2]
    f20 = d20 * m[0, 0] + d21 * m[1, 0] + d22 * m[2, 0]
    f21 = d20 * m[0, 1] + d21 * m[1, 1] + d22 * m[2, 1]
    f22 = d20 * m[0, 2] + d21 * m[1, 2] + d22 * m[2, 2]
    # cofactor matrix C = dJ/dF
    c00, c10, c20, c01, c11, c21, c02, c12, c22 = cofactor_columns(f00, f10, f20, f01, f11, f21,
                                                                  f02, f12, f22)  # fmt: skip
    jm1 = f00 * c00 + f01 * c01 + f02 * c02 - ONE
    return jm1, c00, c01, c02, c10, c11, c12, c20, c21, c22


@njit(inline="always")
def _cell_gradient(c, X, cells, Minv, coef, S, G):
    """``G[c] = kappa V0 (J - 1) cof(F) D_m^-T`` (row-major 3x3) for cell ``c``; returns
    ``(J - 1)`` so that the energy is ``coef[c] (J - 1)^2 / 2``. ``S (8, 3)``: corner signs in
    the state dtype (keeps float32 models in float32 arithmetic)."""
    jm1, c00, c01, c02, c10, c11, c12, c20, c21, c22 = cell_cofactor(
        c, X, cells, Minv, S, S[0, 0] - S[0, 0], S[7, 0]
    )
    m = Minv[c]
    g = coef[c] * jm1
    # G = g C M^T: the force on corner i is -G s_i
    G[c, 0] = g * (c00 * m[0, 0] + c01 * m[0, 1] + c02 * m[0, 2])
    G[c, 1] = g * (c00 * m[1, 0] + c01 * m[1, 1] + c02 * m[1, 2])
    G[c, 2] = g * (c00 * m[2, 0] + c01 * m[2, 1] + c02 * m[2, 2])
    G[c, 3] = g * (c10 * m[0, 0] + c11 * m[0, 1] + c12 * m[0, 2])
    G[c, 4] = g * (c10 * m[1, 0] + c11 * m[1, 1] + c12 * m[1, 2])
    G[c, 5] = g * (c10 * m[2, 0] + c11 * m[2, 1] + c12 * m[2, 2])
    G[c, 6] = g * (c20 * m[0, 0] + c21 * m[0, 1] + c22 * m[0, 2])
    G[c, 7] = g * (c20 * m[1, 0] + c21 * m[1, 1] + c22 * m[1, 2])
    G[c, 8] = g * (c20 * m[2, 0] + c21 * m[2, 1] + c22 * m[2, 2])
    return jm1


@njit(inline="always")
def _axis_sums(a0, a1, a2, a3, a4, a5, a6, a7):
    """``sum_i a_i s_i`` for the 8 corners' values ``a_i`` of one coordinate: the cell's row
    of ``D_s`` (``s_i = (±1, ±1, ±1)``, ``i = dx + 2 dy + 4 dz``) as a butterfly (17 adds, 21
    written out)."""
    e0 = a1 - a0
    e1 = a3 - a2
    e2 = a5 - a4
    e3 = a7 - a6
    s0 = a0 + a1
    s1 = a2 + a3
    s2 = a4 + a5
    s3 = a6 + a7
    return (e0 + e1) + (e2 + e3), (s1 - s0) + (s3 - s2), (s2 + s3) - (s0 + s1)


@njit(inline="always")
def _cell_row(X, rows, offs, RD, CR, G, r, ONE):
    """Row ``r`` of the cell table: the gradient matrices (as ``w_0 .. w_3``,
    :func:`_corner_products`) of cells whose corner 0 is particle
    ``base .. base + length`` (one run: all share the corner offsets ``offs[run]``; particles
    without a cell inside it have ``RD = CR = 0`` and get ``G = 0``) into ``G[:, col + i]``
    (``col = rows[r, 3]``, the column of ``base``: ``p0 + PAD``, see ``volume_layout``).
    Corner loads are ``X[:, p0 + offset]``: contiguous along the run, no index table.

    ``D_m^-1`` drops out: with ``F = D_s D_m^-1``, ``J = det D_s / det D_m`` and ``cof F =
    cof D_s cof D_m^-1 = cof D_s D_m^T / det D_m``, so ``G = kappa V0 (J - 1) cof(F) D_m^-T =
    kappa V0 (J - 1) cof(D_s) / det D_m``. A cell needs two numbers, ``RD[c] = 1 / det D_m``
    and ``CR[c] = kappa V0 / det D_m`` (8 bytes in float32 against 40 for ``D_m^-1`` and the
    coefficient), and 101 operations against 167 (measured: the cell pass 0.23 -> 0.13 ms at
    47^3)."""
    base = rows[r, 0]
    L = rows[r, 1]
    ro = rows[r, 2]
    col = rows[r, 3]
    o1 = offs[ro, 1]
    o2 = offs[ro, 2]
    o3 = offs[ro, 3]
    o4 = offs[ro, 4]
    o5 = offs[ro, 5]
    o6 = offs[ro, 6]
    o7 = offs[ro, 7]
    for i in range(L):
        c = np.uintp(base + i)
        p1 = np.uintp(base + i + o1)
        p2 = np.uintp(base + i + o2)
        p3 = np.uintp(base + i + o3)
        p4 = np.uintp(base + i + o4)
        p5 = np.uintp(base + i + o5)
        p6 = np.uintp(base + i + o6)
        p7 = np.uintp(base + i + o7)
        # D_s = sum_i x_i s_i^T, row by row
        d00, d01, d02 = _axis_sums(X[0, c], X[0, p1], X[0, p2], X[0, p3], X[0, p4], X[0, p5],
                                   X[0, p6], X[0, p7])  # fmt: skip
        d10, d11, d12 = _axis_sums(X[1, c], X[1, p1], X[1, p2], X[1, p3], X[1, p4], X[1, p5],
                                   X[1, p6], X[1, p7])  # fmt: skip
        d20, d21, d22 = _axis_sums(X[2, c], X[2, p1], X[2, p2], X[2, p3], X[2, p4], X[2, p5],
                                   X[2, p6], X[2, p7])  # fmt: skip
        c00 = d11 * d22 - d12 * d21
        c01 = d12 * d20 - d10 * d22
        c02 = d10 * d21 - d11 * d20
        c10 = d02 * d21 - d01 * d22
        c11 = d00 * d22 - d02 * d20
        c12 = d01 * d20 - d00 * d21
        c20 = d01 * d12 - d02 * d11
        c21 = d02 * d10 - d00 * d12
        c22 = d00 * d11 - d01 * d10
        # g = kappa V0 (J - 1) / det D_m, J = det D_s / det D_m
        g = CR[c] * (RD[c] * (d00 * c00 + d01 * c01 + d02 * c02) - ONE)
        q = np.uintp(col + i)
        _corner_products(G, q, 0, g * c00, g * c01, g * c02)
        _corner_products(G, q, 1, g * c10, g * c11, g * c12)
        _corner_products(G, q, 2, g * c20, g * c21, g * c22)


@njit(inline="always")
def _corner_products(G, q, a, A, B, C):
    """Component ``a`` of ``w_j = G_c s_j`` for the corners ``j = 0 .. 3`` of the cell in
    column ``q``, from row ``a`` of its gradient matrix ``(A, B, C)``: ``s_0 = (-, -, -)``,
    ``s_1 = (+, -, -)``, ``s_2 = (-, +, -)``, ``s_3 = (+, +, -)`` (``s_{7-j} = -s_j``, so the
    four are the whole cell's corner forces up to sign)."""
    u = A + B
    v = A - B
    G[a, q] = -u - C
    G[3 + a, q] = v - C
    G[6 + a, q] = -v - C
    G[9 + a, q] = u - C


@njit(inline="always")
def _gather_block(gptr, gseg, G, fext, blk, s, out, so, LF, ZERO):
    """``out[:, so + i] = fext[:, s + i] - sum_k G_{c_k} s_k`` (from ``w_0 .. w_3``, 24 loads)
    for the particles of block
    ``blk`` (from particle ``s``; ``fext`` only when ``LF``), segment by segment: rows
    ``gptr[blk] .. gptr[blk + 1]`` of ``gseg``, each (first ``i``, count, ``o_0 .. o_7``), where
    the ``G`` column of the cell of which ``p`` is corner ``k`` is ``p + o_k`` (a zero column
    where there is none). The loads are thus contiguous along a segment: SIMD loads, not
    gathers (a block lattice is one segment per block)."""
    for g in range(gptr[blk], gptr[blk + 1]):
        i0 = gseg[g, 0]
        i1 = i0 + gseg[g, 1]
        o0, o1, o2, o3 = gseg[g, 2], gseg[g, 3], gseg[g, 4], gseg[g, 5]
        o4, o5, o6, o7 = gseg[g, 6], gseg[g, 7], gseg[g, 8], gseg[g, 9]
        for i in range(i0, i1):
            p = np.uintp(s + i)
            q0 = np.uintp(s + i + o0)
            q1 = np.uintp(s + i + o1)
            q2 = np.uintp(s + i + o2)
            q3 = np.uintp(s + i + o3)
            q4 = np.uintp(s + i + o4)
            q5 = np.uintp(s + i + o5)
            q6 = np.uintp(s + i + o6)
            q7 = np.uintp(s + i + o7)
            for a in range(3):
                # sum_k (G_{c_k} s_k)_a with G s_{7-j} = -G s_j = -w_j (``_corner_products``)
                w = (G[a, q0] - G[a, q7]) + (G[3 + a, q1] - G[3 + a, q6]) + (
                    G[6 + a, q2] - G[6 + a, q5]) + (G[9 + a, q3] - G[9 + a, q4])  # fmt: skip
                base = fext[a, p] if LF else ZERO
                # an unsigned index: a signed one gets numba's wraparound, which blocks SIMD
                out[a, np.uintp(so + i)] = base - w


@functools.cache
def volume_forces_kernel(parallel: bool):
    """The compiled ``kernel(X, rows, offs, RD, CR, S, G, gptr, gseg, F_ext, F)``: ``F =
    F_ext + volume forces at X``: the cell rows' gradients, then a per-particle gather over the
    particle's (at most 8) cells; no scatter, so no races. ``parallel``: both passes as
    parallel loops (rows; blocks of ``GATHER_BLOCK`` particles). ``S (8, 3)`` the corner signs
    in the model dtype (its ``S[7, 0] = 1`` keeps float32 models in float32 arithmetic).

    The arrays are declared non-aliasing, as in the fused explicit step (its ``NOALIAS``):
    without it LLVM versions the loops with overlap tests and the gather stays scalar (measured
    9x slower at 13^3)."""
    from softbody_server.physics.solvers.explicit.kernel import NOALIAS

    PAR = parallel

    @njit(cache=True, nogil=True, fastmath=True, error_model="numpy", parallel=PAR, **NOALIAS)
    def kernel(X, rows, offs, RD, CR, S, G, gptr, gseg, F_ext, F):
        _par = PAR  # referenced so that the closure (numba's cache key) differs per variant
        ONE = S[7, 0]
        for r in prange(rows.shape[0]):
            _cell_row(X, rows, offs, RD, CR, G, r, ONE)
        for b in prange(gptr.shape[0] - 1):
            s = b * GATHER_BLOCK
            _gather_block(gptr, gseg, G, F_ext, b, s, F, s, True, ONE - ONE)

    return kernel


@njit(cache=True, nogil=True)
def volume_energy(X, cells, live, Minv, coef, S, G):
    """Total volume energy [J] (``G`` is overwritten)."""
    e = 0.0
    for q in range(live.shape[0]):
        c = live[q]
        jm1 = _cell_gradient(c, X, cells, Minv, coef, S, G)
        e += 0.5 * coef[c] * jm1 * jm1
    return e


@dataclass
class VolumeTerm:
    """The compiled term's arrays for one model (rebuilt on cuts and k changes)."""

    cells: np.ndarray  # (C, 8) int32, the model's cells
    live: np.ndarray  # (C_live,) int64 live cells
    particle_cells: np.ndarray  # (P, 8) int32: the live cell of which p is corner k, or -1
    Minv: np.ndarray  # (C, 3, 3) D_m^-1 of each cell (model dtype)
    coef: np.ndarray  # (C,) kappa V0 [J] (model dtype)
    signs: np.ndarray  # (8, 3) corner signs (model dtype)
    kappa_a_max: float  # [N/m] max kappa a, for the stability bound
    key: tuple  # what it was built from (assemble reuses it while that stays)
    gradients: np.ndarray  # (C, 9) scratch of the energy (model dtype)
    total: np.ndarray  # (3, P) external + volume forces (model dtype)
    # the step's layout (see _cell_row / _gather_block): cells by corner-0 particle p0
    rows: np.ndarray = None  # (R, 4) int64 (first p0, count, run, its G column) of the cells
    offs: np.ndarray = None  # (runs, 8) int64 corner offsets of each run (offs[:, 0] = 0)
    RD: np.ndarray = None  # (P,) 1 / det D_m of the cell with corner 0 at p (0: none)
    CR: np.ndarray = None  # (P,) kappa V0 / det D_m of that cell (0: none)
    G: np.ndarray = None  # (12, PAD + P + BLOCK) w_0..w_3 of cell p0 at column PAD + p0
    gptr: np.ndarray = None  # (nblocks + 1,) int64: each gather block's rows of gseg
    gseg: np.ndarray = None  # (S, 10) int64 gather segments (first i, count, column offsets)
    tuner: object = None  # kernels.threads.ThreadTuner of the parallel kernel (made on first use)
    pieces: np.ndarray = None  # (Q, 4) the rows cut at block boundaries (block_pieces) ...
    cptr: np.ndarray = None  # (nblocks + 1,) ... each block's; None: a corner before corner 0

    @property
    def step_arrays(self) -> tuple:
        """``(rows, offs, RD, CR, S, G, gptr, gseg)``: what the compiled passes read (the
        fused explicit step takes them as they are)."""
        return (self.rows, self.offs, self.RD, self.CR, self.signs, self.G, self.gptr,
                self.gseg)  # fmt: skip

    def fused_arrays(self, order: bool) -> tuple:
        """The fused explicit step's volume arguments: :attr:`step_arrays` and ``cptr``, with
        the rows as :attr:`pieces` when ``order`` (one thread walks the blocks in order)."""
        rows = self.pieces if order else self.rows
        return (rows, *self.step_arrays[1:], self.cptr if order else self.gptr)

    @property
    def eigen_bound(self) -> float:
        """Bound [N/m] on the term's stiffness per particle near rest."""
        return EIGEN_BOUND * self.kappa_a_max

    kind = "volume"
    h = 0.0  # [s] the substep (set by the step; unused: the term depends on X only)

    def with_external(self, X, V, f_ext, parallel: bool) -> np.ndarray:
        """``f_ext + volume forces at X`` in :attr:`total` (returned); ``V`` unused (the force
        term interface of :attr:`solvers.base.StepArrays.terms`)."""
        args = (X, *self.step_arrays, f_ext, self.total)
        if not parallel:
            volume_forces_kernel(False)(*args)
            return self.total
        from softbody_server.physics.kernels import threads

        if self.tuner is None:
            self.tuner = threads.ThreadTuner(numba.get_num_threads())
        # a loaded machine stalls a two-thread sweep at its barrier: the tuner falls back
        threads.run_tuned(self.tuner, True, volume_forces_kernel(True), args, 256)
        return self.total

    def forces(self, X) -> np.ndarray:
        """``(3, P)`` volume forces at ``X`` (a new array; tests and diagnostics)."""
        return self.with_external(X, None, np.zeros_like(self.total), False).copy()

    def energy(self, X) -> float:
        g = np.empty_like(self.gradients)
        return float(volume_energy(X, self.cells, self.live, self.Minv, self.coef, self.signs, g))


def placeholder_step_arrays(dtype) -> tuple:
    """Small arrays of the types of :meth:`VolumeTerm.fused_arrays`, for a compiled step
    without the term (which never reads them)."""
    z = np.zeros((1, 1), dtype)
    zi, z1 = np.zeros((1, 4), np.int64), np.zeros(1, np.int64)
    return (zi, zi, z[0], z[0], z, z, z1, zi, z1)


def build_volume_term(model, stiffness: float, spring_stiffness: float) -> VolumeTerm:
    """The term for ``model``'s live cells: ``stiffness`` kappa [Pa], 0 = from the material."""
    rest = np.asarray(model.rest_positions, np.float64)
    cells = np.ascontiguousarray(model.cells, np.int32).reshape(-1, 8)
    C = cells.shape[0]
    P = rest.shape[0]
    signs = np.array([[2 * (i & 1) - 1, 2 * ((i >> 1) & 1) - 1, 2 * ((i >> 2) & 1) - 1]
                      for i in range(8)], np.float64)  # fmt: skip
    dm = np.einsum("cia,ib->cab", rest[cells], signs) if C else np.zeros((0, 3, 3))
    det = np.linalg.det(dm) if C else np.zeros(0)
    live = np.asarray(model.cell_alive, bool) & (np.abs(det) > 0)
    minv = np.zeros((C, 3, 3))
    if live.any():
        minv[live] = np.linalg.inv(dm[live])
    v0 = np.abs(det) / 64.0
    edge = np.cbrt(v0)  # a for a cube
    if stiffness > 0:
        kappa = np.full(C, float(stiffness))
    else:
        kappa = VOLUME_ALPHA * float(spring_stiffness) / np.maximum(edge, 1e-300)
    coef = np.where(live, kappa * v0, 0.0)
    idx = np.flatnonzero(live)
    particle_cells = np.full((P, 8), -1, np.int32)
    for k in range(8):
        particle_cells[cells[idx, k], k] = idx
    dtype = model.dtype
    rows, offs, RD, CR, pcT, pad = cell_layout(cells, idx, det, coef, P)
    gptr, gseg = gather_layout(pcT, pad, GATHER_BLOCK)
    pieces, cptr = block_pieces(rows, P, GATHER_BLOCK)
    return VolumeTerm(
        pieces=pieces,
        cptr=cptr if offs.min() >= 0 else None,
        rows=rows,
        offs=offs,
        RD=np.ascontiguousarray(RD, dtype),
        CR=np.ascontiguousarray(CR, dtype),
        G=np.zeros((12, pad + P + GATHER_BLOCK), dtype),
        gptr=gptr,
        gseg=gseg,
        cells=cells,
        live=idx.astype(np.int64),
        particle_cells=particle_cells,
        Minv=np.ascontiguousarray(minv, dtype),
        coef=np.ascontiguousarray(coef, dtype),
        signs=np.ascontiguousarray(signs, dtype),
        kappa_a_max=float((kappa * edge)[live].max()) if live.any() else 0.0,
        key=(),
        gradients=np.zeros((C, 9), dtype),
        total=np.zeros((3, P), dtype),
    )


def _largest_edge(model) -> float:
    """The largest rest cell edge [m] of ``model`` (cached on the immutable model)."""
    cached = getattr(model, "_volume_edge", None)
    if cached is None:
        cells = np.asarray(model.cells).reshape(-1, 8)
        rest = np.asarray(model.rest_positions, np.float64)
        if cells.shape[0]:
            # corner 0 -> 1, 2, 4 are the three edges of a cell
            d = rest[cells[:, [1, 2, 4]]] - rest[cells[:, [0]]]
            cached = float(np.linalg.norm(d, axis=2).max())
        else:
            cached = 0.0
        object.__setattr__(model, "_volume_edge", cached)
    return cached


def volume_stiffness_bound(model, params) -> float:
    """Bound [N/m] on the volume term's stiffness per particle near rest (0 when it is off):
    ``EIGEN_BOUND kappa a``, which is ``EIGEN_BOUND VOLUME_ALPHA k`` for the default kappa."""
    if not getattr(params, "volume", False):
        return 0.0
    if params.volume_stiffness > 0:
        return EIGEN_BOUND * float(params.volume_stiffness) * _largest_edge(model)
    return EIGEN_BOUND * VOLUME_ALPHA * float(params.stiffness)


@njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def volume_jacobians(X, cells, live, Minv, coef, S, w, Gv, W, JM1):
    """Per live cell ``q`` (``c = live[q]``): ``Gv[q, k] = dJ/dx_k`` (8, 3), the gradient of the
    cell's volume ratio ``J`` with respect to its corner ``k``; ``W[q] = w coef[c]`` (``w`` a
    scalar, ``h^2`` in the implicit solve) and ``JM1[q] = J - 1``. ``W g g^T`` is then the
    Gauss-Newton Hessian of ``w E_c`` (``E_c = coef (J - 1)^2 / 2``; the dropped term
    ``coef (J - 1) d^2J/dx^2`` is indefinite) and ``-coef (J - 1) g`` its force. Float64."""
    G1 = np.empty((1, 9))
    one = np.ones(1)
    for q in range(live.shape[0]):
        c = live[q]
        # J - 1 from _cell_gradient at a unit coefficient (its G1 = (J - 1) dJ/dD_s cannot be
        # divided by J - 1 at rest: dJ/dD_s is rebuilt from D_s below)
        JM1[q] = _cell_gradient(0, X, cells[c : c + 1], Minv[c : c + 1], one, S, G1)
        W[q] = w * coef[c]
        m = Minv[c]
        d = np.zeros((3, 3))
        for i in range(8):
            p = cells[c, i]
            for a in range(3):
                for b in range(3):
                    d[a, b] += X[a, p] * S[i, b]
        f = d @ m
        cof = np.empty((3, 3))
        cof[0, 0] = f[1, 1] * f[2, 2] - f[1, 2] * f[2, 1]
        cof[0, 1] = f[1, 2] * f[2, 0] - f[1, 0] * f[2, 2]
        cof[0, 2] = f[1, 0] * f[2, 1] - f[1, 1] * f[2, 0]
        cof[1, 0] = f[0, 2] * f[2, 1] - f[0, 1] * f[2, 2]
        cof[1, 1] = f[0, 0] * f[2, 2] - f[0, 2] * f[2, 0]
        cof[1, 2] = f[0, 1] * f[2, 0] - f[0, 0] * f[2, 1]
        cof[2, 0] = f[0, 1] * f[1, 2] - f[0, 2] * f[1, 1]
        cof[2, 1] = f[0, 2] * f[1, 0] - f[0, 0] * f[1, 2]
        cof[2, 2] = f[0, 0] * f[1, 1] - f[0, 1] * f[1, 0]
        cm = cof @ m.T  # dJ/dD_s; dJ/dx_k = cm s_k
        for k in range(8):
            for a in range(3):
                Gv[q, k, a] = cm[a, 0] * S[k, 0] + cm[a, 1] * S[k, 1] + cm[a, 2] * S[k, 2]
