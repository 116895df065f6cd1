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

Cells of one parity class of their grid coordinates share no corner, so the force kernel sweeps
the 8 classes one after another, each as a race-free parallel loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange

VOLUME_ALPHA = 2.0  # kappa a / k when the scene's stiffness is 0 (chosen by measurement)
EIGEN_BOUND = 8.0  # the term's largest eigenvalue: 4 kappa a at rest (exact), x2 margin for stretch


@njit(inline="always")
def _cell_force(c, X, cells, Minv, coef, F):
    """Add cell ``c``'s volume forces to ``F (3, P)``; return its energy."""
    d00 = d01 = d02 = d10 = d11 = d12 = d20 = d21 = d22 = 0.0
    for i in range(8):
        p = cells[c, i]
        sx = 2.0 * (i & 1) - 1.0
        sy = 2.0 * ((i >> 1) & 1) - 1.0
        sz = 2.0 * ((i >> 2) & 1) - 1.0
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
    c00 = f11 * f22 - f12 * f21
    c01 = f12 * f20 - f10 * f22
    c02 = f10 * f21 - f11 * f20
    c10 = f02 * f21 - f01 * f22
    c11 = f00 * f22 - f02 * f20
    c12 = f01 * f20 - f00 * f21
    c20 = f01 * f12 - f02 * f11
    c21 = f02 * f10 - f00 * f12
    c22 = f00 * f11 - f01 * f10
    J = f00 * c00 + f01 * c01 + f02 * c02
    g = coef[c] * (J - 1.0)
    # G = g C M^T: the force on corner i is -G s_i
    g00 = g * (c00 * m[0, 0] + c01 * m[0, 1] + c02 * m[0, 2])
    g01 = g * (c00 * m[1, 0] + c01 * m[1, 1] + c02 * m[1, 2])
    g02 = g * (c00 * m[2, 0] + c01 * m[2, 1] + c02 * m[2, 2])
    g10 = g * (c10 * m[0, 0] + c11 * m[0, 1] + c12 * m[0, 2])
    g11 = g * (c10 * m[1, 0] + c11 * m[1, 1] + c12 * m[1, 2])
    g12 = g * (c10 * m[2, 0] + c11 * m[2, 1] + c12 * m[2, 2])
    g20 = g * (c20 * m[0, 0] + c21 * m[0, 1] + c22 * m[0, 2])
    g21 = g * (c20 * m[1, 0] + c21 * m[1, 1] + c22 * m[1, 2])
    g22 = g * (c20 * m[2, 0] + c21 * m[2, 1] + c22 * m[2, 2])
    for i in range(8):
        p = cells[c, i]
        sx = 2.0 * (i & 1) - 1.0
        sy = 2.0 * ((i >> 1) & 1) - 1.0
        sz = 2.0 * ((i >> 2) & 1) - 1.0
        F[0, p] -= g00 * sx + g01 * sy + g02 * sz
        F[1, p] -= g10 * sx + g11 * sy + g12 * sz
        F[2, p] -= g20 * sx + g21 * sy + g22 * sz
    return 0.5 * coef[c] * (J - 1.0) * (J - 1.0)


@njit(cache=True, nogil=True, fastmath=True)
def volume_forces_serial(X, cells, order, colour_start, Minv, coef, F):
    """Add every live cell's volume force to ``F (3, P)`` (one thread)."""
    for q in range(colour_start[8]):
        _cell_force(order[q], X, cells, Minv, coef, F)


@njit(cache=True, nogil=True, fastmath=True, parallel=True)
def volume_forces_parallel(X, cells, order, colour_start, Minv, coef, F):
    """Add every live cell's volume force to ``F (3, P)``: one race-free parallel sweep per
    parity class of cells (cells of one class share no corner)."""
    for col in range(8):
        lo = colour_start[col]
        hi = colour_start[col + 1]
        for q in prange(lo, hi):
            _cell_force(order[q], X, cells, Minv, coef, F)


@njit(cache=True, nogil=True)
def volume_energy(X, cells, order, colour_start, Minv, coef, scratch):
    """Total volume energy [J] (``scratch (3, P)`` receives the forces as a by-product)."""
    e = 0.0
    for q in range(colour_start[8]):
        e += _cell_force(order[q], X, cells, Minv, coef, scratch)
    return e


@dataclass
class VolumeTerm:
    """The compiled term's arrays for one model (rebuilt on cuts and k changes)."""

    cells: np.ndarray  # (C, 8) int32, the model's cells
    order: np.ndarray  # (C_live,) int64 live cells sorted by parity class
    colour_start: np.ndarray  # (9,) int64 class boundaries in ``order``
    Minv: np.ndarray  # (C, 3, 3) D_m^-1 of each cell (model dtype)
    coef: np.ndarray  # (C,) kappa V0 [J] (model dtype)
    kappa_a_max: float  # [N/m] max kappa a, for the stability bound
    forces: np.ndarray  # (3, P) scratch (model dtype)
    total: np.ndarray  # (3, P) external + volume forces (model dtype)

    @property
    def eigen_bound(self) -> float:
        """Bound [N/m] on the term's stiffness per particle near rest."""
        return EIGEN_BOUND * self.kappa_a_max

    def add_forces(self, X, parallel: bool) -> None:
        """``forces = volume forces at X`` (overwrites)."""
        self.forces.fill(0)
        kernel = volume_forces_parallel if parallel else volume_forces_serial
        kernel(X, self.cells, self.order, self.colour_start, self.Minv, self.coef, self.forces)

    def with_external(self, X, f_ext, parallel: bool) -> np.ndarray:
        """``f_ext + volume forces at X`` in :attr:`total` (returned)."""
        self.add_forces(X, parallel)
        np.add(self.forces, f_ext, out=self.total)
        return self.total

    def energy(self, X) -> float:
        scratch = np.zeros_like(self.forces)
        return float(
            volume_energy(
                X, self.cells, self.order, self.colour_start, self.Minv, self.coef, scratch
            )  # fmt: skip
        )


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
    # parity class of each cell from its corner 0's lattice coordinates
    g = np.asarray(model.particle_grid, np.int64)[cells[:, 0]] if C else np.zeros((0, 3), np.int64)
    colour = (g[:, 0] & 1) + 2 * (g[:, 1] & 1) + 4 * (g[:, 2] & 1)
    idx = np.flatnonzero(live)
    order = idx[np.argsort(colour[idx], kind="stable")].astype(np.int64)
    counts = np.bincount(colour[idx], minlength=8)
    colour_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    dtype = model.dtype
    return VolumeTerm(
        cells=cells,
        order=order,
        colour_start=colour_start,
        Minv=np.ascontiguousarray(minv, dtype),
        coef=np.ascontiguousarray(coef, dtype),
        kappa_a_max=float((kappa * edge)[live].max()) if live.any() else 0.0,
        forces=np.zeros((3, P), dtype),
        total=np.zeros((3, P), dtype),
    )
