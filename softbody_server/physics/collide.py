"""Particle contacts between bodies and within a body (``[effects.collisions]``, issue 10).

Every live particle is a sphere of the contact ``radius`` r; two particles closer than the
contact distance ``d = 2 r`` repel with the penalty force

    f_n = max(k_c (d - |x_p - x_q|) - c_n w_n, 0) n,   n = (x_p - x_q) / |x_p - x_q|,

(``w_n`` the normal relative velocity, ``c_n`` the material's damping b: dissipative only, and the
clamp at 0 never pulls), plus Coulomb friction by a persistent tangential anchor per contact pair
(the spring-and-slider of Cundall & Strack 1979): the pair keeps the relative position
``a = r - s`` where its tangential spring is relaxed; at each force evaluation

    s = P_t (r - a)  limited to |s| <= mu f_n / k_t  (the anchor slides along with the cone),
    f_t = -k_t s - c_n w_t  limited to |f_t| <= mu f_n,

with ``P_t`` the projection onto the contact plane and ``k_t = k_c`` (the pair's stiffness
matrix stays k_c I, so the explicit stability bound is unchanged). A new contact starts with
s = 0. Below the cone the spring holds the pair still (no creep: a block on a 20 deg incline of
another body moves under 0.1 mm/s); on it the friction is exactly mu f_n (sliding at
g (sin - mu cos)). Anchors live per particle, ``ANCHORS`` slots of (partner, a), written only by
that particle, in two buffers (read the last, write the next, swap): race-free and
allocation-free; both sides of a pair compute exactly negated s, so the third law still holds
to rounding. Anchors are cleared on a reset, a change of the contact coefficients and a cut.
Friction and damping only dissipate, the anchor's slide and the loss of an anchor only lose its
spring energy; the
elastic parts ``1/2 k_c (d - r)^2`` and ``1/2 k_t |s|^2`` per pair are counted in
:meth:`ContactTerm.energy`, so contacts create no energy (the hard-case rule).

Which pairs: surface particles (:func:`surface_particles`) of different bodies when ``bodies``,
of one body when ``self``, except lattice neighbours (same body, integer grid coordinates within
1 on every axis); dead and interior particles never collide. Particles are numbered body by
body in ``[[bodies]]`` order (:meth:`Model.from_lattices`); ``body_of`` maps a particle to its
body.

Broad phase: a uniform grid, rebuilt at every force evaluation by a counting sort (the
equivalent of Teschner et al. 2003's spatial hash without hashing): the grid covers the bounding
box of the particles that can collide now, with cells of edge ``d`` (coarser only when the box
would need more than ``8 P`` cells), numbered x fastest, so the three cells of a row around a
particle are one contiguous range of the sorted particles (9 ranges instead of 27 hashed cells,
no hash collisions to filter; measured on the ``pile`` scene: 170 -> see the README). Every pair
within ``d`` lies in the 27 cells around a particle's cell; rows farther than ``d`` are skipped.
Which particles enter the grid: surface particles only, and without self contacts only those
inside another body's bounding box grown by ``d`` (for two stacked bodies: the contact layer).
The forces are GATHERED: each particle sums its own contacts (every pair is evaluated from both
sides, with exactly negated differences), so the parallel loop has no races and Newton's third
law holds to rounding. All arrays are allocated when the term is built (no allocation in the
step).

Defaults: ``radius = 0`` -> ``RADIUS_FRACTION`` a (a = the smallest lattice spacing). The issue
proposed a / 4 (d = a / 2); but a particle centred over another lattice's square cell face is
a / sqrt(2) = 0.71 a from the face's four corners, so with d = a / 2 an offset block sinks into
the one below (measured: tests/test_collisions.py::test_default_radius_closes_face_gaps).
``RADIUS_FRACTION = 0.4`` (d = 0.8 a) closes the gaps. ``stiffness = 0`` -> k_c = the spring
stiffness k; the explicit step's stability bound adds :attr:`ContactTerm.eigen_bound`.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import njit, prange

from softbody_server.physics.kernels import threads

RADIUS_FRACTION = 0.4  # default radius / lattice spacing (0.25 lets an offset block sink)
PARTICLE_CHUNK = 256  # particles a parallel worker takes at a time (dynamic schedule)
CONTACTS = 4  # contacts a particle has at most against an undeformed lattice within d = 0.8 a

# parameter vector slots
P_D, P_K, P_C, P_MU, P_M, P_H, P_BODIES, P_SELF, P_KT = range(9)
P_COUNT = 9
ANCHORS = 16  # tangential anchors a particle keeps (contacts beyond get damping friction only)
# grid geometry slots (written by build_grid): lower corner, cell edge, cells per axis
G_LO, G_E, G_N = 0, 3, 4
G_COUNT = 7


@njit(cache=True, nogil=True)
def build_grid(X, surf, body, boxes, near, selfc, d, capacity, geo, cid, start, cursor, order,
               sX):  # fmt: skip
    """Counting sort of the colliding particles into a dense grid over their bounding box.

    ``surf`` lists the particles that may collide (the surface). One collides now when it is
    finite and (without self contacts) inside another body's bounding box grown by ``d``
    (``boxes (B, 6)`` scratch), tested only against the bodies whose grown box meets its own
    body's (``near (B, B)`` scratch, from the bodies' boxes). The box test is symmetric:
    a particle within d of another body's particle lies in that body's grown box, so both of a
    pair are in the grid or neither is. Cells have edge ``e >= d`` (``e = d`` unless the box
    would need more than ``capacity`` cells), numbered x fastest: cell ``c`` holds
    ``order[start[c]:start[c + 1]]``, and the three cells of a row around a particle are one
    contiguous range. ``cid[p]`` is p's cell, -1 when it does not collide (set for ``surf``
    only: the others stay -1); ``geo`` the grid's corner, edge and shape; ``sX`` the positions
    in sorted order. Returns the number of particles in the grid (``order[:n]``)."""
    B = boxes.shape[0]
    if not selfc:
        for b in range(B):
            for a in range(3):
                boxes[b, a] = np.inf
                boxes[b, 3 + a] = -np.inf
        for i in range(surf.shape[0]):
            p = surf[i]
            b = body[p]
            for a in range(3):
                boxes[b, a] = min(boxes[b, a], X[a, p])
                boxes[b, 3 + a] = max(boxes[b, 3 + a], X[a, p])
        for b in range(B):
            for c in range(B):
                ok = b != c
                for a in range(3):
                    ok = (
                        ok
                        and boxes[b, a] - d <= boxes[c, 3 + a]
                        and boxes[c, a] <= boxes[b, 3 + a] + d
                    )
                near[b, c] = ok
    lo0 = lo1 = lo2 = np.inf
    hi0 = hi1 = hi2 = -np.inf
    n_in = 0
    for i in range(surf.shape[0]):
        p = surf[i]
        x = X[0, p]
        y = X[1, p]
        z = X[2, p]
        cid[p] = -1
        if not (abs(x) < 1e12 and abs(y) < 1e12 and abs(z) < 1e12):
            continue
        if not selfc:
            inside = False
            bp = body[p]
            for b in range(B):
                if near[bp, b] and (boxes[b, 0] - d <= x <= boxes[b, 3] + d
                                    and boxes[b, 1] - d <= y <= boxes[b, 4] + d
                                    and boxes[b, 2] - d <= z <= boxes[b, 5] + d):  # fmt: skip
                    inside = True
                    break
            if not inside:
                continue
        cid[p] = 0
        n_in += 1
        lo0 = min(lo0, x)
        lo1 = min(lo1, y)
        lo2 = min(lo2, z)
        hi0 = max(hi0, x)
        hi1 = max(hi1, y)
        hi2 = max(hi2, z)
    if n_in == 0:
        geo[G_E] = d
        geo[G_N] = geo[G_N + 1] = geo[G_N + 2] = 1
        start[0] = start[1] = 0
        return 0
    e = d
    while ((hi0 - lo0) / e + 1.0) * ((hi1 - lo1) / e + 1.0) * ((hi2 - lo2) / e + 1.0) > capacity:
        e *= 1.25  # coarser cells: still >= d, so the 27 around a particle hold all partners
    nx = int((hi0 - lo0) / e) + 1
    ny = int((hi1 - lo1) / e) + 1
    nz = int((hi2 - lo2) / e) + 1
    geo[G_LO] = lo0
    geo[G_LO + 1] = lo1
    geo[G_LO + 2] = lo2
    geo[G_E] = e
    geo[G_N] = nx
    geo[G_N + 1] = ny
    geo[G_N + 2] = nz
    C = nx * ny * nz
    inv = 1.0 / e
    for c in range(C + 1):
        start[c] = 0
    for i in range(surf.shape[0]):
        p = surf[i]
        if cid[p] < 0:
            continue
        ix = min(int((X[0, p] - lo0) * inv), nx - 1)
        iy = min(int((X[1, p] - lo1) * inv), ny - 1)
        iz = min(int((X[2, p] - lo2) * inv), nz - 1)
        c = ix + nx * (iy + ny * iz)
        cid[p] = c
        start[c + 1] += 1
    for c in range(C):
        start[c + 1] += start[c]
    for c in range(C):
        cursor[c] = start[c]
    for i in range(surf.shape[0]):
        p = surf[i]
        c = cid[p]
        if c >= 0:
            k = cursor[c]
            order[k] = p
            sX[0, k] = X[0, p]
            sX[1, k] = X[1, p]
            sX[2, k] = X[2, p]
            cursor[c] = k + 1
    return n_in


@njit(inline="always")
def _skip(p, q, body, grid, bodies, selfc):
    """True when the pair (p, q) never collides: lattice neighbours, or a kind not asked for."""
    if body[q] == body[p]:
        if not selfc:
            return True
        return (abs(grid[p, 0] - grid[q, 0]) <= 1 and abs(grid[p, 1] - grid[q, 1]) <= 1
                and abs(grid[p, 2] - grid[q, 2]) <= 1)  # fmt: skip
    return not bodies


@njit(inline="always")
def _gather(p, X, V, body, grid, geo, cid, start, order, sX, par, arow, aq, ar, an, bq, br, bn,
            F_ext, F):  # fmt: skip
    fx = F_ext[0, p]
    fy = F_ext[1, p]
    fz = F_ext[2, p]
    c = cid[p]
    row_a = arow[p]
    n_new = 0
    if c >= 0:
        d = par[P_D]
        d2 = d * d
        kc = par[P_K]
        cn = par[P_C]
        mu = par[P_MU]
        kt = par[P_KT]
        n_old = an[row_a] if row_a >= 0 else 0
        bodies = par[P_BODIES] != 0
        selfc = par[P_SELF] != 0
        e = geo[G_E]
        nx = int(geo[G_N])
        ny = int(geo[G_N + 1])
        nz = int(geo[G_N + 2])
        xp = X[0, p]
        yp = X[1, p]
        zp = X[2, p]
        ix = c % nx
        iy = (c // nx) % ny
        iz = c // (nx * ny)
        # distances from the particle to its cell's lower and upper faces in y and z
        ly = yp - (geo[G_LO + 1] + iy * e)
        lz = zp - (geo[G_LO + 2] + iz * e)
        x0 = max(ix - 1, 0)
        x1 = min(ix + 1, nx - 1)
        for dz in range(-1, 2):
            jz = iz + dz
            if jz < 0 or jz >= nz:
                continue
            ez = lz if dz < 0 else (e - lz if dz > 0 else 0.0)
            for dy in range(-1, 2):
                jy = iy + dy
                if jy < 0 or jy >= ny:
                    continue
                ey = ly if dy < 0 else (e - ly if dy > 0 else 0.0)
                if ey * ey + ez * ez >= d2:
                    continue  # the whole row is farther than d
                row = nx * (jy + ny * jz)
                for s in range(start[row + x0], start[row + x1 + 1]):
                    rx = xp - sX[0, s]
                    ry = yp - sX[1, s]
                    rz = zp - sX[2, s]
                    r2 = rx * rx + ry * ry + rz * rz
                    if r2 >= d2 or r2 == 0.0:
                        continue  # too far, or p itself
                    q = order[s]
                    if _skip(p, q, body, grid, bodies, selfc):
                        continue
                    r = math.sqrt(r2)
                    nxv = rx / r
                    nyv = ry / r
                    nzv = rz / r
                    wx = V[0, p] - V[0, q]
                    wy = V[1, p] - V[1, q]
                    wz = V[2, p] - V[2, q]
                    wn = wx * nxv + wy * nyv + wz * nzv
                    fn = kc * (d - r) - cn * wn
                    if fn <= 0.0:
                        continue
                    fx += fn * nxv
                    fy += fn * nyv
                    fz += fn * nzv
                    if mu > 0.0 and row_a >= 0:
                        # the pair's anchor (stored relative position r - s), if it has one
                        sx = sy = sz = 0.0
                        for k in range(n_old):
                            if aq[row_a, k] == q:
                                sx = rx - ar[row_a, k, 0]
                                sy = ry - ar[row_a, k, 1]
                                sz = rz - ar[row_a, k, 2]
                                sn = sx * nxv + sy * nyv + sz * nzv
                                sx -= sn * nxv
                                sy -= sn * nyv
                                sz -= sn * nzv
                                sm = math.sqrt(sx * sx + sy * sy + sz * sz)
                                smax = mu * fn / kt
                                if sm > smax:  # slide: the anchor follows to the cone
                                    sc = smax / sm
                                    sx *= sc
                                    sy *= sc
                                    sz *= sc
                                break
                        if n_new < ANCHORS:
                            bq[row_a, n_new] = q
                            br[row_a, n_new, 0] = rx - sx
                            br[row_a, n_new, 1] = ry - sy
                            br[row_a, n_new, 2] = rz - sz
                            n_new += 1
                        tx = wx - wn * nxv
                        ty = wy - wn * nyv
                        tz = wz - wn * nzv
                        gx = -kt * sx - cn * tx
                        gy = -kt * sy - cn * ty
                        gz = -kt * sz - cn * tz
                        gm = math.sqrt(gx * gx + gy * gy + gz * gz)
                        if gm > mu * fn:
                            sc = mu * fn / gm
                            gx *= sc
                            gy *= sc
                            gz *= sc
                        fx += gx
                        fy += gy
                        fz += gz
    if row_a >= 0:
        bn[row_a] = n_new
    F[0, p] = fx
    F[1, p] = fy
    F[2, p] = fz


@njit(cache=True, nogil=True, fastmath=True, parallel=True)
def contact_forces_parallel(n_in, X, V, body, grid, geo, cid, start, order, sX, par, arow, aq,
                            ar, an, bq, br, bn, F_ext, F):  # fmt: skip
    """``F += contact forces at (X, V)`` for the ``n_in`` particles in the grid (already built;
    ``F`` holds ``F_ext``, the anchors' new counts ``bn`` zeros): a parallel gather in sorted
    order, race-free (each particle writes its own column and anchor row). Also the one-thread
    path: numba compiles this loop body 6x faster than the same loop without ``parallel``
    (2 x 22^3 bodies: 1.3 vs 7.9 ms on one thread)."""
    for s in prange(n_in):
        _gather(order[s], X, V, body, grid, geo, cid, start, order, sX, par, arow, aq, ar, an,
                bq, br, bn, F_ext, F)  # fmt: skip


@njit(cache=True, nogil=True)
def contact_pairs(X, body, grid, geo, cid, start, order, par, arow, aq, ar, an, out_energy):
    """Number of colliding pairs (p < q) and their elastic energy summed into
    ``out_energy[0]`` (grid already built): ``1/2 k_c (d - r)^2`` normal, plus the tangential
    anchor spring's ``1/2 k_t |s|^2`` with s as the next force evaluation takes it (within the
    friction cone of the elastic normal force)."""
    d = par[P_D]
    kc = par[P_K]
    kt = par[P_KT]
    mu = par[P_MU]
    bodies = par[P_BODIES] != 0
    selfc = par[P_SELF] != 0
    nx = int(geo[G_N])
    ny = int(geo[G_N + 1])
    nz = int(geo[G_N + 2])
    n = 0
    e = 0.0
    for p in range(X.shape[1]):
        c = cid[p]
        if c < 0:
            continue
        ix = c % nx
        iy = (c // nx) % ny
        iz = c // (nx * ny)
        for jz in range(max(iz - 1, 0), min(iz + 2, nz)):
            for jy in range(max(iy - 1, 0), min(iy + 2, ny)):
                row = nx * (jy + ny * jz)
                for s in range(start[row + max(ix - 1, 0)], start[row + min(ix + 1, nx - 1) + 1]):
                    q = order[s]
                    if q <= p or _skip(p, q, body, grid, bodies, selfc):
                        continue
                    r2 = 0.0
                    for a in range(3):
                        r2 += (X[a, p] - X[a, q]) ** 2
                    if r2 < d * d:
                        r = math.sqrt(r2)
                        pen = d - r
                        e += 0.5 * kc * pen * pen
                        n += 1
                        row_a = arow[p]
                        if mu <= 0.0 or row_a < 0 or r == 0.0:
                            continue
                        for k in range(an[row_a]):
                            if aq[row_a, k] != q:
                                continue
                            s2 = 0.0
                            sn = 0.0
                            for a in range(3):
                                sn += (X[a, p] - X[a, q] - ar[row_a, k, a]) * (X[a, p] - X[a, q])
                            sn /= r
                            for a in range(3):
                                sa = X[a, p] - X[a, q] - ar[row_a, k, a]
                                sa -= sn * (X[a, p] - X[a, q]) / r
                                s2 += sa * sa
                            smax = mu * kc * pen / kt
                            s2 = min(s2, smax * smax)
                            e += 0.5 * kt * s2
                            break
    out_energy[0] = e
    return n


class ContactTerm:
    """The compiled contact term of one model (a force term of ``StepArrays.terms``)."""

    kind = "contacts"

    def __init__(self, model, *, radius: float, stiffness: float, damping: float, friction: float,
                 mass: float, bodies: bool, self_contacts: bool):  # fmt: skip
        P = model.particle_count
        self.model = model
        body = np.zeros(P, np.int32)
        for i, part in enumerate(model.parts):
            body[part.particle_start : part.particle_start + part.particle_count] = i
        self.body_of = body
        self.boxes = np.zeros((max(len(model.parts), 1), 6))
        self.near = np.zeros((len(self.boxes), len(self.boxes)), np.bool_)
        self.grid = np.ascontiguousarray(model.particle_grid, np.int32)
        self.cid = np.full(P, -1, np.int32)
        self.surface = surface_particles(model)  # also (re)allocates the anchors
        # dense grid cells: 8 per particle at most (a coarser edge beyond; clearing them is part
        # of every rebuild)
        self.capacity = max(1024, 8 * P)
        self.geo = np.zeros(G_COUNT)
        # int32 indices: half the memory the step streams through (P < 2^31)
        self.start = np.zeros(self.capacity + 1, np.int32)
        self.cursor = np.zeros(self.capacity, np.int32)
        self.order = np.zeros(max(P, 1), np.int32)
        self.sX = np.zeros((3, max(P, 1)), model.dtype)
        self.total = np.zeros((3, P), model.dtype)
        self.par = np.zeros(P_COUNT, np.float64)
        self.h = 0.0
        self.tuner = threads.ThreadTuner(numba.get_num_threads())
        self.set_coefficients(radius=radius, stiffness=stiffness, damping=damping,
                              friction=friction, mass=mass, bodies=bodies,
                              self_contacts=self_contacts)  # fmt: skip

    @property
    def surface(self) -> np.ndarray:
        """``(P,) bool`` the particles that collide (:func:`surface_particles`)."""
        return self._surface

    @surface.setter
    def surface(self, surface) -> None:
        """New colliding particles (a new model, a cut): one anchor row each, all cleared."""
        self._surface = np.asarray(surface, bool)
        rows = np.flatnonzero(self._surface)
        self.surface_index = rows.astype(np.int32)
        self.cid[:] = -1
        self.anchor_row = np.full(len(self._surface), -1, np.int64)
        self.anchor_row[rows] = np.arange(len(rows))
        R = max(len(rows), 1)
        # two buffers: a force evaluation reads one and writes the other (then they swap)
        dtype = self.model.dtype  # float32 models keep float32 anchors (half the memory)
        self._anchors = [
            (np.zeros((R, ANCHORS), np.int32), np.zeros((R, ANCHORS, 3), dtype),
             np.zeros(R, np.int32))
            for _ in range(2)
        ]  # fmt: skip

    def clear_anchors(self) -> None:
        """Forget every tangential anchor (a restart of the simulator, a coefficient change)."""
        for _, _, count in self._anchors:
            count[:] = 0

    def set_coefficients(self, *, radius, stiffness, damping, friction, mass, bodies,
                         self_contacts) -> None:  # fmt: skip
        """Set the coefficients; the anchors are forgotten when any changes (a wind or a push
        re-assembles the step with the same ones: the anchors stay)."""
        before = self.par.copy()
        self.radius = float(radius)
        self.distance = 2.0 * self.radius
        self.stiffness = float(stiffness)
        self.damping = float(damping)
        par = self.par
        par[P_D] = self.distance
        par[P_K] = self.stiffness
        par[P_C] = self.damping
        par[P_MU] = float(friction)
        par[P_M] = float(mass)
        par[P_BODIES] = 1.0 if bodies else 0.0
        par[P_SELF] = 1.0 if self_contacts else 0.0
        par[P_KT] = self.stiffness  # tangential anchor springs: k_t = k_c (same bound)
        if not np.array_equal(before, par):
            self.clear_anchors()

    @property
    def eigen_bound(self) -> float:
        """Bound [N/m] on the term's stiffness per particle: ``CONTACTS`` contacts, each 2 k_c
        on a row (Gershgorin: its own diagonal and the partner's off-diagonal entry)."""
        return 2.0 * CONTACTS * self.stiffness

    @property
    def damping_bound(self) -> float:
        """Bound [N s/m] on the term's damping per particle (as :attr:`eigen_bound`)."""
        return 2.0 * CONTACTS * self.damping

    def _build(self, X) -> int:
        return build_grid(X, self.surface_index, self.body_of, self.boxes, self.near,
                          self.par[P_SELF] != 0, self.distance, self.capacity, self.geo, self.cid,
                          self.start, self.cursor, self.order, self.sX)  # fmt: skip

    def with_external(self, X, V, f_ext, parallel: bool) -> np.ndarray:
        """``f_ext + contact forces at (X, V)`` in :attr:`total` (returned). ``parallel``: on
        the thread count a :class:`ThreadTuner` picks from measured times, else one thread."""
        self.par[P_H] = self.h
        n_in = self._build(X)
        old, new = self._anchors
        np.copyto(self.total, f_ext)
        new[2][:] = 0
        args = (n_in, X, V, self.body_of, self.grid, self.geo, self.cid, self.start, self.order,
                self.sX, self.par, self.anchor_row, *old, *new, f_ext, self.total)  # fmt: skip
        threads.run_tuned(self.tuner, parallel, contact_forces_parallel, args, PARTICLE_CHUNK)
        self._anchors = [new, old]
        return self.total

    def forces(self, X, V) -> np.ndarray:
        """``(3, P)`` contact forces at (X, V) (a new array; tests and diagnostics)."""
        return self.with_external(X, V, np.zeros_like(self.total), False).copy()

    def pairs(self, X) -> tuple[int, float]:
        """(number of pairs in contact, their elastic energy [J]) at X."""
        self._build(X)
        e = np.zeros(1)
        n = contact_pairs(X, self.body_of, self.grid, self.geo, self.cid, self.start, self.order,
                          self.par, self.anchor_row, *self._anchors[0], e)  # fmt: skip
        return int(n), float(e[0])

    def energy(self, X) -> float:
        return self.pairs(X)[1]


def surface_particles(model) -> np.ndarray:
    """``(P,) bool``: live particles with fewer than 26 live lattice neighbours in their body.
    Only these collide: an interior particle is reached only through its body's surface layer,
    which the penalty and the substep bound keep from being crossed (at 21^3 this drops 70 % of
    the particles from the broad phase)."""
    P = model.particle_count
    out = np.zeros(P, bool)
    alive = np.asarray(model.alive, bool)
    for part in model.parts:
        sl = slice(part.particle_start, part.particle_start + part.particle_count)
        g = np.asarray(model.particle_grid[sl], np.int64)
        if g.shape[0] == 0:
            continue
        g = g - g.min(0) + 1
        occ = np.zeros(tuple(g.max(0) + 2), np.int8)
        occ[g[:, 0], g[:, 1], g[:, 2]] = alive[sl]
        count = np.zeros(g.shape[0], np.int64)
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for dz in (-1, 0, 1):
                    if dx or dy or dz:
                        count += occ[g[:, 0] + dx, g[:, 1] + dy, g[:, 2] + dz]
        out[sl] = alive[sl] & (count < 26)
    return out


def default_radius(model) -> float:
    """``RADIUS_FRACTION`` of the smallest lattice spacing (the shortest rest spring)."""
    if model.spring_count:
        a = float(np.min(model.rest_length))
    else:
        a = float(model.cell_size or 0.01)
    return RADIUS_FRACTION * a
