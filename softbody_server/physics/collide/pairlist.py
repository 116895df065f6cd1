"""The candidate pair list with a skin (a Verlet list; the model:
:mod:`softbody_server.physics.collide`).

At a build (:mod:`.build`), every pair of colliding particles closer than ``reach = d + skin``
goes into a per-particle list (row ``i`` of surface particle ``surf[i]`` holds its partners
``nbr[rs[i]:rs[i] + cnt[i]]``, both sides of a pair, in the grid's sorted order). The list stays
exact while no pair of particles has moved relative to each other by more than the skin since
the build: a pair now closer than d was then closer than d + skin, so it is in the list (Verlet
1967; the body-box prefilter of :func:`grid.build_grid` is grown by the same reach, so it holds
too). :func:`moved_beyond` bounds the relative displacement per pair of bodies at every force
evaluation (a body's own motion cancels: blocks falling side by side keep their list;
:func:`allowance` lets bodies that were far apart move by their gap less d); the list is
rebuilt only when the bound fails. Each list slot keeps its pair's tangential anchor (``act``:
the pair was in contact at the last evaluation, ``ar``: the anchor), written only by the row's
particle; a rebuild carries every anchor over to the new slot of the same pair.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from softbody_server.physics.collide.grid import _body_boxes
from softbody_server.physics.collide.slots import HALF_SKIN_MARGIN


@njit(cache=True, nogil=True)
def moved_beyond(X, surf, body_rows, Xb, dbox, allow, selfc, half2):
    """True when the list may miss a contact at X: some pair of bodies (A, B) moved relative to
    each other by more than ``allow[A, B]`` since the build (``Xb``: the positions then, by
    surface index; body b's rows ``body_rows[b]:body_rows[b + 1]``), or a colliding particle is
    not finite. Each body's displacements since the
    build lie in a ball around the centre c of their box (``dbox (B, 6)`` scratch) of radius m
    (the largest distance from c), so a pair's relative displacement is at most
    ``m_A + m_B + |c_A - c_B|`` (bodies falling together move little relative to each other:
    the list is kept). A body with itself (A = B) counts only with self contacts (``selfc``).
    Checked first: whether every particle moved at most ``sqrt(half2)``, half the skin (that
    holds the bound as well, in one pass)."""
    for i in range(surf.shape[0]):  # first the plain bound: no particle moved half the skin
        p = surf[i]
        u0 = X[0, p] - Xb[0, i]
        u1 = X[1, p] - Xb[1, i]
        u2 = X[2, p] - Xb[2, i]
        if not (u0 * u0 + u1 * u1 + u2 * u2 <= half2):
            break
    else:
        return False  # (bodies at rest: one pass)
    B = dbox.shape[0]
    for b in range(B):  # body b's rows in registers (particles are numbered body by body)
        lo0 = lo1 = lo2 = np.inf
        hi0 = hi1 = hi2 = -np.inf
        for i in range(body_rows[b], body_rows[b + 1]):
            p = surf[i]
            u0 = X[0, p] - Xb[0, i]
            u1 = X[1, p] - Xb[1, i]
            u2 = X[2, p] - Xb[2, i]
            if not (abs(u0) + abs(u1) + abs(u2) < 1e12):
                return True  # not finite
            lo0 = min(lo0, u0)
            lo1 = min(lo1, u1)
            lo2 = min(lo2, u2)
            hi0 = max(hi0, u0)
            hi1 = max(hi1, u1)
            hi2 = max(hi2, u2)
        dbox[b, 0] = lo0
        dbox[b, 1] = lo1
        dbox[b, 2] = lo2
        dbox[b, 3] = hi0
        dbox[b, 4] = hi1
        dbox[b, 5] = hi2
    if _boxes_hold(body_rows, dbox, allow, selfc):
        return False  # (the box bound holds: so does the tighter one below; one pass less)
    for b in range(B):  # in place: the centre (0:3); its largest distance (3; -1: no rows)
        for a in range(3):
            dbox[b, a] = 0.5 * (dbox[b, a] + dbox[b, 3 + a])
        m2 = -1.0
        for i in range(body_rows[b], body_rows[b + 1]):
            p = surf[i]
            u0 = X[0, p] - Xb[0, i] - dbox[b, 0]
            u1 = X[1, p] - Xb[1, i] - dbox[b, 1]
            u2 = X[2, p] - Xb[2, i] - dbox[b, 2]
            m2 = max(m2, u0 * u0 + u1 * u1 + u2 * u2)
        dbox[b, 3] = math.sqrt(m2) if m2 >= 0.0 else -1.0
    for b in range(B):
        if dbox[b, 3] < 0.0:
            continue
        for c in range(b if selfc else b + 1, B):
            if dbox[c, 3] < 0.0:
                continue
            dc = math.sqrt((dbox[b, 0] - dbox[c, 0]) ** 2 + (dbox[b, 1] - dbox[c, 1]) ** 2
                           + (dbox[b, 2] - dbox[c, 2]) ** 2)  # fmt: skip
            if not (dbox[b, 3] + dbox[c, 3] + dc <= allow[b, c]):
                return True
    return False


@njit(inline="always")
def _boxes_hold(body_rows, dbox, allow, selfc):
    """True when the bound of :func:`moved_beyond` holds with each body's displacements taken in
    the ball around its box's centre of radius the box's half diagonal (at least the largest
    distance from the centre, which the tighter bound takes: a third pass over the particles),
    with a margin of 1e-9 for rounding: then the tighter bound holds too, and the list is kept
    on the same substeps (bodies falling without deforming). ``dbox``: each body's box of
    displacements (lower, upper), left as it is."""
    B = dbox.shape[0]
    for b in range(B):
        if body_rows[b + 1] == body_rows[b]:
            continue
        hb = 0.5 * math.sqrt((dbox[b, 3] - dbox[b, 0]) ** 2 + (dbox[b, 4] - dbox[b, 1]) ** 2
                             + (dbox[b, 5] - dbox[b, 2]) ** 2)  # fmt: skip
        for c in range(b if selfc else b + 1, B):
            if body_rows[c + 1] == body_rows[c]:
                continue
            hc = 0.5 * math.sqrt((dbox[c, 3] - dbox[c, 0]) ** 2 + (dbox[c, 4] - dbox[c, 1]) ** 2
                                 + (dbox[c, 5] - dbox[c, 2]) ** 2)  # fmt: skip
            dc2 = 0.0
            for a in range(3):
                dc2 += (0.5 * (dbox[b, a] + dbox[b, 3 + a] - dbox[c, a] - dbox[c, 3 + a])) ** 2
            if not (hb + hc + math.sqrt(dc2) <= allow[b, c] * (1.0 - 1e-9)):
                return False
    return True


@njit(cache=True, nogil=True)
def allowance(X, surf, body, dbox, near, distance, skin, allow, known):
    """``allow[A, B]``, the relative displacement of bodies A and B that keeps a list built at X
    exact: the skin (a pair now closer than d was closer than d + skin, so it is listed), or,
    for bodies whose colliding particles' boxes are g > d + skin apart, g - d (no pair of them
    can have come within d). Both times ``HALF_SKIN_MARGIN`` (rounding). ``dbox (B, 6)``: the
    bodies' boxes at X when ``known`` (the grid's build made them), else scratch for them;
    ``near (B, B)``: scratch."""
    B = dbox.shape[0]
    if not known:
        _body_boxes(X, surf, body, dbox, near, 0.0)
    for b in range(B):
        for c in range(B):
            g2 = 0.0
            for a in range(3):
                g = max(dbox[b, a] - dbox[c, 3 + a], dbox[c, a] - dbox[b, 3 + a], 0.0)
                g2 += g * g
            g = math.sqrt(g2) if (b != c and abs(g2) < 1e300) else 0.0
            allow[b, c] = max(skin, g - distance) * HALF_SKIN_MARGIN
