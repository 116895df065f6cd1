"""Floor contact and the speed clamp as compiled passes over a state (rk4, implicit-euler).

The explicit solvers' fused kernel applies the same floor rule inline
(``physics.solvers.explicit.kernel``); obstacles use it too (``physics.obstacles``).
"""

from __future__ import annotations

import numpy as np
from numba import njit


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
