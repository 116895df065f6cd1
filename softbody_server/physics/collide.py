"""Particle contacts between bodies and within a body (``[effects.collisions]``, issue 10).

Every live particle is a sphere of the contact ``radius`` r; two particles closer than the
contact distance ``d = 2 r`` repel with the penalty force

    f_n = max(k_c (d - |x_p - x_q|) - c_n w_n, 0) n,   n = (x_p - x_q) / |x_p - x_q|,

(``w_n`` the normal relative velocity, ``c_n`` the material's damping b: dissipative only, and the
clamp at 0 never pulls), plus Coulomb friction against the tangential relative velocity ``w_t``:

    f_t = -min(mu |f_n|, m |w_t| / (2 h CONTACTS)) w_t / |w_t|,

the cap regularising the stick: the friction of one substep never reverses ``w_t`` (the pair's
relative velocity changes by 2 h f / m, shared among at most ``CONTACTS`` contacts). Friction
and damping only dissipate; the elastic part has the energy ``1/2 k_c (d - r)^2`` per pair,
counted in :meth:`ContactTerm.energy`, so contacts create no energy (the hard-case rule).

Which pairs: surface particles (:func:`surface_particles`) of different bodies when ``bodies``,
of one body when ``self``, except lattice neighbours (same body, integer grid coordinates within
1 on every axis); dead and interior particles never collide. Particles are numbered body by
body in ``[[bodies]]`` order (:meth:`Model.from_lattices`); ``body_of`` maps a particle to its
body.

Broad phase: a uniform hash grid (Teschner et al. 2003) of cell edge ``d``, rebuilt every force
evaluation by a counting sort of the particles into ``T`` hashed buckets (``T`` a power of two
>= 2 P). Every pair within ``d`` lies in one of the 27 cells around a particle's cell; cells
farther than ``d`` from the particle are skipped, and a bucket entry counts only when its integer
cell coordinates are the cell looked for (two cells can share a bucket). The forces are
GATHERED: each particle sums its own contacts (every pair is evaluated from both sides, with
exactly negated differences), so the parallel loop has no races and Newton's third law holds to
rounding. All arrays are allocated when the term is built (no allocation in the step).

Defaults: ``radius = 0`` -> ``RADIUS_FRACTION`` a (a = the smallest lattice spacing). The issue
proposed a / 4 (d = a / 2); but a particle centred over another lattice's square cell face is
a / sqrt(2) = 0.71 a from the face's four corners, so with d = a / 2 an offset block sinks into
the one below (measured: tests/test_collisions.py::test_default_radius_closes_face_gaps).
``RADIUS_FRACTION = 0.4`` (d = 0.8 a) closes the gaps. ``stiffness = 0`` -> k_c = the spring
stiffness k; the explicit step's stability bound adds :attr:`ContactTerm.eigen_bound`.
"""

from __future__ import annotations

import math
import time

import numba
import numpy as np
from numba import njit, prange

from softbody_server.physics import integrators

RADIUS_FRACTION = 0.4  # default radius / lattice spacing (0.25 lets an offset block sink)
PARTICLE_CHUNK = 256  # particles a parallel worker takes at a time (dynamic schedule)
CONTACTS = 4  # contacts a particle has at most against an undeformed lattice within d = 0.8 a

# parameter vector slots
P_D, P_K, P_C, P_MU, P_M, P_H, P_BODIES, P_SELF = range(8)
P_COUNT = 8


@njit(inline="always")
def _hash(cx, cy, cz, mask):
    return ((cx * 73856093) ^ (cy * 19349663) ^ (cz * 83492791)) & mask


@njit(inline="always")
def _key(cx, cy, cz):
    """One int64 per cell (21 bits an axis; cells 2^21 apart share a key only if they also share
    a bucket, and then lie farther apart than any contact: the distance test rejects them)."""
    return (cx & 0x1FFFFF) | ((cy & 0x1FFFFF) << 21) | ((cz & 0x1FFFFF) << 42)


@njit(cache=True, nogil=True)
def build_grid(X, alive, body, boxes, selfc, d, mask, cell, hsh, start, cursor, order, skey, sX):
    """Counting sort of the colliding particles into ``mask + 1`` hashed buckets of cells of
    edge ``d``: bucket ``t`` holds ``order[start[t]:start[t + 1]]``; ``cell (3, P) int64`` the
    integer cell of each particle, ``hsh (P,)`` its bucket, -1 for a particle that cannot
    collide now: not in ``alive`` (the surface), non-finite, or (without self contacts) outside
    every other body's bounding box grown by ``d`` (``boxes (B, 6)`` scratch). The box test is
    symmetric: a particle within d of another body's particle lies in that body's grown box, so
    both of a pair are in the grid or neither is."""
    P = X.shape[1]
    T = mask + 1
    B = boxes.shape[0]
    inv_cell = 1.0 / d
    for b in range(B):
        for a in range(3):
            boxes[b, a] = np.inf
            boxes[b, 3 + a] = -np.inf
    if not selfc:
        for p in range(P):
            if alive[p]:
                b = body[p]
                for a in range(3):
                    boxes[b, a] = min(boxes[b, a], X[a, p])
                    boxes[b, 3 + a] = max(boxes[b, 3 + a], X[a, p])
    for t in range(T + 1):
        start[t] = 0
    for p in range(P):
        x = X[0, p] * inv_cell
        y = X[1, p] * inv_cell
        z = X[2, p] * inv_cell
        if not alive[p] or not (abs(x) < 1e15 and abs(y) < 1e15 and abs(z) < 1e15):
            hsh[p] = -1
            continue
        if not selfc:
            near = False
            bp = body[p]
            for b in range(B):
                if b != bp and (boxes[b, 0] - d <= X[0, p] <= boxes[b, 3] + d
                                and boxes[b, 1] - d <= X[1, p] <= boxes[b, 4] + d
                                and boxes[b, 2] - d <= X[2, p] <= boxes[b, 5] + d):  # fmt: skip
                    near = True
                    break
            if not near:
                hsh[p] = -1
                continue
        cx = np.int64(math.floor(x))
        cy = np.int64(math.floor(y))
        cz = np.int64(math.floor(z))
        cell[0, p] = cx
        cell[1, p] = cy
        cell[2, p] = cz
        hh = _hash(cx, cy, cz, mask)
        hsh[p] = hh
        start[hh + 1] += 1
    for t in range(T):
        start[t + 1] += start[t]
    for t in range(T):
        cursor[t] = start[t]
    for p in range(P):
        hh = hsh[p]
        if hh >= 0:
            order[cursor[hh]] = p
            cursor[hh] += 1
    # the sorted copy: a bucket's keys and positions lie contiguous
    for s in range(start[T]):
        q = order[s]
        skey[s] = _key(cell[0, q], cell[1, q], cell[2, q])
        sX[0, s] = X[0, q]
        sX[1, s] = X[1, q]
        sX[2, s] = X[2, q]


@njit(inline="always")
def _gather(p, X, V, body, grid, cell, hsh, start, order, skey, sX, mask, par, F_ext, F):
    fx = F_ext[0, p]
    fy = F_ext[1, p]
    fz = F_ext[2, p]
    if hsh[p] >= 0:
        d = par[P_D]
        d2 = d * d
        kc = par[P_K]
        cn = par[P_C]
        mu = par[P_MU]
        cap_coef = par[P_M] / (2.0 * par[P_H] * CONTACTS) if par[P_H] > 0 else 0.0
        bodies = par[P_BODIES] != 0
        selfc = par[P_SELF] != 0
        xp = X[0, p]
        yp = X[1, p]
        zp = X[2, p]
        cx = cell[0, p]
        cy = cell[1, p]
        cz = cell[2, p]
        # distances from the particle to its cell's lower and upper faces, per axis
        lx = xp - cx * d
        ly = yp - cy * d
        lz = zp - cz * d
        bp = body[p]
        for dz in range(-1, 2):
            ez = lz if dz < 0 else (d - lz if dz > 0 else 0.0)
            for dy in range(-1, 2):
                ey = ly if dy < 0 else (d - ly if dy > 0 else 0.0)
                for dx in range(-1, 2):
                    ex = lx if dx < 0 else (d - lx if dx > 0 else 0.0)
                    if ex * ex + ey * ey + ez * ez >= d2:
                        continue  # the whole cell is farther than d
                    qx = cx + dx
                    qy = cy + dy
                    qz = cz + dz
                    hh = _hash(qx, qy, qz, mask)
                    key = _key(qx, qy, qz)
                    for s in range(start[hh], start[hh + 1]):
                        if skey[s] != key:
                            continue  # another cell in this bucket
                        rx = xp - sX[0, s]
                        ry = yp - sX[1, s]
                        rz = zp - sX[2, s]
                        r2 = rx * rx + ry * ry + rz * rz
                        if r2 >= d2 or r2 == 0.0:
                            continue  # too far, or p itself
                        q = order[s]
                        if body[q] == bp:
                            if not selfc:
                                continue
                            if (abs(grid[p, 0] - grid[q, 0]) <= 1
                                    and abs(grid[p, 1] - grid[q, 1]) <= 1
                                    and abs(grid[p, 2] - grid[q, 2]) <= 1):  # fmt: skip
                                continue
                        elif not bodies:
                            continue
                        r = math.sqrt(r2)
                        nx = rx / r
                        ny = ry / r
                        nz = rz / r
                        wx = V[0, p] - V[0, q]
                        wy = V[1, p] - V[1, q]
                        wz = V[2, p] - V[2, q]
                        wn = wx * nx + wy * ny + wz * nz
                        fn = kc * (d - r) - cn * wn
                        if fn <= 0.0:
                            continue
                        fx += fn * nx
                        fy += fn * ny
                        fz += fn * nz
                        if mu > 0.0:
                            tx = wx - wn * nx
                            ty = wy - wn * ny
                            tz = wz - wn * nz
                            wt = math.sqrt(tx * tx + ty * ty + tz * tz)
                            if wt > 0.0:
                                ft = min(mu * fn, cap_coef * wt) / wt
                                fx -= ft * tx
                                fy -= ft * ty
                                fz -= ft * tz
    F[0, p] = fx
    F[1, p] = fy
    F[2, p] = fz


@njit(cache=True, nogil=True, fastmath=True, parallel=True)
def contact_forces_parallel(X, V, body, grid, cell, hsh, start, order, skey, sX, mask, par, F_ext,
                            F):  # fmt: skip
    """``F = F_ext + contact forces at (X, V)`` (grid already built): a parallel gather,
    race-free (each particle writes its own column). Also the one-thread path: numba compiles
    this loop body 6x faster than the same loop without ``parallel`` (2 x 22^3 bodies: 1.3 vs
    7.9 ms on one thread)."""
    for p in prange(X.shape[1]):
        _gather(p, X, V, body, grid, cell, hsh, start, order, skey, sX, mask, par, F_ext, F)


@njit(cache=True, nogil=True)
def contact_pairs(X, body, grid, cell, hsh, start, order, mask, par, out_energy):
    """Number of colliding pairs (p < q) and their elastic energy ``1/2 k_c (d - r)^2`` summed
    into ``out_energy[0]`` (grid already built)."""
    d = par[P_D]
    kc = par[P_K]
    bodies = par[P_BODIES] != 0
    selfc = par[P_SELF] != 0
    n = 0
    e = 0.0
    for p in range(X.shape[1]):
        if hsh[p] < 0:
            continue
        for dz in range(-1, 2):
            for dy in range(-1, 2):
                for dx in range(-1, 2):
                    qx = cell[0, p] + dx
                    qy = cell[1, p] + dy
                    qz = cell[2, p] + dz
                    hh = _hash(qx, qy, qz, mask)
                    for s in range(start[hh], start[hh + 1]):
                        q = order[s]
                        if q <= p or cell[0, q] != qx or cell[1, q] != qy or cell[2, q] != qz:
                            continue
                        if body[q] == body[p]:
                            if not selfc:
                                continue
                            if (abs(grid[p, 0] - grid[q, 0]) <= 1
                                    and abs(grid[p, 1] - grid[q, 1]) <= 1
                                    and abs(grid[p, 2] - grid[q, 2]) <= 1):  # fmt: skip
                                continue
                        elif not bodies:
                            continue
                        r2 = 0.0
                        for a in range(3):
                            r2 += (X[a, p] - X[a, q]) ** 2
                        if r2 < d * d:
                            pen = d - math.sqrt(r2)
                            e += 0.5 * kc * pen * pen
                            n += 1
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
        self.grid = np.ascontiguousarray(model.particle_grid, np.int32)
        self.surface = surface_particles(model)
        # buckets: 4 per colliding (surface) particle; clearing them is part of every rebuild
        T = 1024
        while T < 4 * int(self.surface.sum()):
            T *= 2
        self.mask = T - 1
        self.cell = np.zeros((3, P), np.int64)
        self.hsh = np.full(P, -1, np.int64)
        self.start = np.zeros(T + 1, np.int64)
        self.cursor = np.zeros(T, np.int64)
        self.order = np.zeros(max(P, 1), np.int64)
        self.skey = np.zeros(max(P, 1), np.int64)
        self.sX = np.zeros((3, max(P, 1)), model.dtype)
        self.total = np.zeros((3, P), model.dtype)
        self.par = np.zeros(P_COUNT, np.float64)
        self.h = 0.0
        self.tuner = integrators.ThreadTuner(numba.get_num_threads())
        self.set_coefficients(radius=radius, stiffness=stiffness, damping=damping,
                              friction=friction, mass=mass, bodies=bodies,
                              self_contacts=self_contacts)  # fmt: skip

    def set_coefficients(self, *, radius, stiffness, damping, friction, mass, bodies,
                         self_contacts) -> None:  # fmt: skip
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

    @property
    def eigen_bound(self) -> float:
        """Bound [N/m] on the term's stiffness per particle: ``CONTACTS`` contacts, each 2 k_c
        on a row (Gershgorin: its own diagonal and the partner's off-diagonal entry)."""
        return 2.0 * CONTACTS * self.stiffness

    @property
    def damping_bound(self) -> float:
        """Bound [N s/m] on the term's damping per particle (as :attr:`eigen_bound`)."""
        return 2.0 * CONTACTS * self.damping

    def _build(self, X) -> None:
        build_grid(X, self.surface, self.body_of, self.boxes, self.par[P_SELF] != 0,
                   self.distance, self.mask, self.cell, self.hsh, self.start, self.cursor,
                   self.order, self.skey, self.sX)  # fmt: skip

    def with_external(self, X, V, f_ext, parallel: bool) -> np.ndarray:
        """``f_ext + contact forces at (X, V)`` in :attr:`total` (returned). ``parallel``: on
        the thread count a :class:`ThreadTuner` picks from measured times, else one thread."""
        self.par[P_H] = self.h
        self._build(X)
        args = (X, V, self.body_of, self.grid, self.cell, self.hsh, self.start, self.order,
                self.skey, self.sX, self.mask, self.par, f_ext, self.total)  # fmt: skip
        before = numba.get_num_threads()
        if not parallel:
            threads = 1
        elif integrators.ADAPTIVE_THREADS:
            threads = self.tuner.choose()
        else:
            threads = before
        numba.set_num_threads(min(threads, before))
        try:
            t0 = time.perf_counter()
            with numba.parallel_chunksize(PARTICLE_CHUNK):
                contact_forces_parallel(*args)
            if parallel and integrators.ADAPTIVE_THREADS:
                self.tuner.record(threads, time.perf_counter() - t0)
        finally:
            numba.set_num_threads(before)
        return self.total

    def forces(self, X, V) -> np.ndarray:
        """``(3, P)`` contact forces at (X, V) (a new array; tests and diagnostics)."""
        return self.with_external(X, V, np.zeros_like(self.total), False).copy()

    def pairs(self, X) -> tuple[int, float]:
        """(number of pairs in contact, their elastic energy [J]) at X."""
        self._build(X)
        e = np.zeros(1)
        n = contact_pairs(X, self.body_of, self.grid, self.cell, self.hsh, self.start, self.order,
                          self.mask, self.par, e)  # fmt: skip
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
