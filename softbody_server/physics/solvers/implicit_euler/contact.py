"""The implicit-euler solver's constraints: frozen particles and the floor as velocity
constraints of the PCG solve (the solve filters them), new floor contacts found after a solve,
and Coulomb friction on the contacts (a force, and the test that sticking did not reverse)."""

from __future__ import annotations

import numpy as np
from numba import njit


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
