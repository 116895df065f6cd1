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
``J = 0`` back to ``J = 1``, its rest orientation. Hourglass (checkerboard) modes leave ``J``
unchanged: the springs resist those.

``kappa`` [Pa] is the scene's ``stiffness``; 0 chooses ``kappa = VOLUME_ALPHA k / a`` from the
spring stiffness ``k`` and the cell edge ``a``. Its largest eigenvalue contribution near rest is
at most ``12 kappa a`` per particle (Gershgorin over the 8 cells of a particle), which the
explicit step's stability limit adds to the springs' bound.

The kernel runs in two race-free passes: each live cell's gradient matrix ``G_c`` (9 numbers),
then each particle gathers ``-G_c s_k`` from the (at most 8) cells of which it is corner ``k``,
adding the external forces on the way (the fused step reads the sum as its external force).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numba import njit, prange

from softbody_server.geometry.mat3 import cofactor_columns

VOLUME_ALPHA = 2.0  # kappa a / k when the scene's stiffness is 0 (chosen by measurement)
EIGEN_BOUND = 8.0  # the term's largest eigenvalue: 4 kappa a at rest (exact), x2 margin for stretch


@njit(inline="always")
def _cell_gradient(c, X, cells, Minv, coef, S, G):
    """``G[c] = kappa V0 (J - 1) cof(F) D_m^-T`` (row-major 3x3) for cell ``c``; returns
    ``(J - 1)`` so that the energy is ``coef[c] (J - 1)^2 / 2``. ``S (8, 3)``: corner signs in
    the state dtype (keeps float32 models in float32 arithmetic)."""
    zero = S[0, 0] - S[0, 0]
    d00 = d01 = d02 = d10 = d11 = d12 = d20 = d21 = d22 = zero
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
    jm1 = f00 * c00 + f01 * c01 + f02 * c02 - S[7, 0]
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
def _gather(p, particle_cells, S, G, F_ext, F):
    """``F[:, p] = F_ext[:, p] - sum over the live cells of p of G_c s_k`` (p is corner k)."""
    fx = F_ext[0, p]
    fy = F_ext[1, p]
    fz = F_ext[2, p]
    for k in range(8):
        c = particle_cells[p, k]
        if c < 0:
            continue
        sx = S[k, 0]
        sy = S[k, 1]
        sz = S[k, 2]
        fx -= G[c, 0] * sx + G[c, 1] * sy + G[c, 2] * sz
        fy -= G[c, 3] * sx + G[c, 4] * sy + G[c, 5] * sz
        fz -= G[c, 6] * sx + G[c, 7] * sy + G[c, 8] * sz
    F[0, p] = fx
    F[1, p] = fy
    F[2, p] = fz


@njit(cache=True, nogil=True, fastmath=True)
def volume_forces_serial(X, cells, live, Minv, coef, S, G, particle_cells, F_ext, F):
    """``F = F_ext + volume forces at X`` (one thread): per-cell gradients, then a per-particle
    gather over the particle's (at most 8) cells; no scatter, so no races."""
    for q in range(live.shape[0]):
        _cell_gradient(live[q], X, cells, Minv, coef, S, G)
    for p in range(X.shape[1]):
        _gather(p, particle_cells, S, G, F_ext, F)


@njit(cache=True, nogil=True, fastmath=True, parallel=True)
def volume_forces_parallel(X, cells, live, Minv, coef, S, G, particle_cells, F_ext, F):
    """As :func:`volume_forces_serial`, both passes as parallel loops."""
    for q in prange(live.shape[0]):
        _cell_gradient(live[q], X, cells, Minv, coef, S, G)
    for p in prange(X.shape[1]):
        _gather(p, particle_cells, S, G, F_ext, F)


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
    gradients: np.ndarray  # (C, 9) scratch (model dtype)
    total: np.ndarray  # (3, P) external + volume forces (model dtype)
    tuner: object = None  # kernels.threads.ThreadTuner of the parallel kernel (made on first use)

    @property
    def eigen_bound(self) -> float:
        """Bound [N/m] on the term's stiffness per particle near rest."""
        return EIGEN_BOUND * self.kappa_a_max

    kind = "volume"
    h = 0.0  # [s] the substep (set by the step; unused: the term depends on X only)

    def with_external(self, X, V, f_ext, parallel: bool) -> np.ndarray:
        """``f_ext + volume forces at X`` in :attr:`total` (returned); ``V`` unused (the force
        term interface of :attr:`solvers.base.StepArrays.terms`)."""
        args = (X, self.cells, self.live, self.Minv, self.coef, self.signs, self.gradients,
                self.particle_cells, f_ext, self.total)  # fmt: skip
        if not parallel:
            volume_forces_serial(*args)
            return self.total
        from softbody_server.physics.kernels import threads

        if self.tuner is None:
            self.tuner = threads.ThreadTuner(numba.get_num_threads())
        # a loaded machine stalls a two-thread sweep at its barrier: the tuner falls back
        threads.run_tuned(self.tuner, True, volume_forces_parallel, args, 256)
        return self.total

    def forces(self, X) -> np.ndarray:
        """``(3, P)`` volume forces at ``X`` (a new array; tests and diagnostics)."""
        return self.with_external(X, None, np.zeros_like(self.total), False).copy()

    def energy(self, X) -> float:
        g = np.empty_like(self.gradients)
        return float(volume_energy(X, self.cells, self.live, self.Minv, self.coef, self.signs, g))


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
    return VolumeTerm(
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
