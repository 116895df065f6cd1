"""The contact term of one model: its scratch, coefficients and anchors
(the model: :mod:`softbody_server.physics.collide`)."""

from __future__ import annotations

import numba
import numpy as np

from softbody_server.physics.collide.build import fill_rows, list_pairs
from softbody_server.physics.collide.contact import TINY, TINY32, contact_pairs, contact_step
from softbody_server.physics.collide.grid import build_grid
from softbody_server.physics.collide.pairlist import allowance, moved_beyond
from softbody_server.physics.collide.slots import (
    CONTACTS,
    F_COUNT,
    F_ONE,
    F_TINY,
    G_COUNT,
    HALF_SKIN_MARGIN,
    P_BODIES,
    P_C,
    P_COUNT,
    P_D,
    P_H,
    P_K,
    P_KT,
    P_M,
    P_MU,
    P_SELF,
    PARTICLE_CHUNK,
    RADIUS_FRACTION,
    SKIN,
    SLOTS,
)
from softbody_server.physics.kernels import threads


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
        self.dbox = np.zeros_like(self.boxes)  # scratch of the skin check
        self.allow = np.zeros((len(self.boxes), len(self.boxes)))  # its bounds (at a build)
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
        self.sB = np.zeros(max(P, 1), np.int32)  # the bodies in sorted order
        self.total = np.zeros((3, P), model.dtype)
        self.par = np.zeros(P_COUNT, np.float64)
        self.fpar = np.zeros(F_COUNT, model.dtype)  # the force kernel's (set_coefficients)
        self.h = 0.0
        self.skin = SKIN  # the pair list's skin, a fraction of the contact distance
        self.builds = 0  # pair list builds so far (diagnostics)
        # one thread: the skin check and the forces in one call (False: two, as with threads;
        # the same arithmetic: bench_collisions --parts times the check on its own)
        self.fused = True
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
        # each body's rows (the surface in particle order: body by body)
        self.body_rows = np.searchsorted(self.body_of[rows], np.arange(len(self.boxes) + 1))
        R = max(len(rows), 1)
        self.Xb = np.zeros((3, R), self.model.dtype)  # the positions at the list's build
        # two pair lists: the current one, and the one a rebuild writes (carrying the anchors)
        self._lists = [self._new_list(R, SLOTS * R) for _ in range(2)]
        self._owners = [self._new_owners(R, SLOTS * R) for _ in range(2)]
        self.cown = np.zeros(R, np.int32)  # scratch of a build: the pairs each row owns
        self.PA = np.zeros((2, SLOTS * R // 2), np.int32)  # scratch of a build: the pairs
        self.stale = True

    def _new_owners(self, rows: int, slots: int) -> tuple:
        """A list's owner slots: each one's twin (``tw``), each row's first (``own0``), the rows
        that own pairs, those with twin slots and those with any (``orow``, ``trow``, ``urow``,
        their counts ``nrows``); and the force kernel's scratch (``pf``: the force of each slot's
        pair from its owner)."""
        return (np.zeros(slots, np.int32), np.zeros(rows, np.int32), np.zeros(rows, np.int32),
                np.zeros(rows, np.int32), np.zeros(rows, np.int32), np.zeros(3, np.int32),
                np.zeros((slots, 3), self.model.dtype))  # fmt: skip

    def _new_list(self, rows: int, slots: int) -> tuple:
        """An empty pair list: row starts, partners, anchor flags and anchors (float32 models
        keep float32 anchors: half the memory)."""
        return (np.zeros(rows + 1, np.int32), np.zeros(rows, np.int32), np.zeros(slots, np.int32),
                np.zeros(slots, np.uint8), np.zeros((slots, 3), self.model.dtype))  # fmt: skip

    @property
    def _anchors(self) -> list:
        """The current list's (partners, anchors, flags) first, then the other's (tests)."""
        return [(nbr, ar, act) for _, _, nbr, act, ar in self._lists]

    def clear_anchors(self) -> None:
        """Forget every tangential anchor (a restart of the simulator, a coefficient change)."""
        for _, _, _, act, _ in self._lists:
            act[:] = 0
        self.stale = True  # a fresh list: a replay after a reset sums in the same order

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
        self.fpar[:P_COUNT] = par  # (in the model's dtype: a float32 model's contact forces
        self.fpar[F_ONE] = 1.0  # are float32 arithmetic, 8-12 % of the force pass)
        self.fpar[F_TINY] = TINY32 if self.fpar.dtype == np.float32 else TINY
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

    @property
    def reach(self) -> float:
        """[m] the pair list's reach: the contact distance plus the skin."""
        return self.distance * (1.0 + self.skin)

    def _build(self, X, reach: float) -> int:
        return build_grid(X, self.surface_index, self.body_of, self.boxes, self.near,
                          self.par[P_SELF] != 0, reach, self.capacity, self.geo, self.cid,
                          self.start, self.cursor, self.order, self.sX, self.sB)  # fmt: skip

    def _rebuild(self, X, parallel: bool) -> None:
        """A new pair list at X, the anchors carried over; grows the slots when a build needs
        more than ever before (the only allocation, amortised)."""
        reach = self.reach
        n_in = self._build(X, reach)
        while True:
            pairs = list_pairs(n_in, X, self.body_of, self.grid, self.geo, self.cid, self.start,
                               self.order, self.sX, self.sB, reach, self.par[P_BODIES] != 0,
                               self.par[P_SELF] != 0, self.PA)  # fmt: skip
            if pairs < self.PA.shape[1]:
                break
            self.PA = np.zeros((2, 2 * pairs + 1), np.int32)
        if 2 * pairs > self._lists[1][2].shape[0]:
            R = len(self.Xb[0])
            self._lists[1] = self._new_list(R, 4 * pairs)
            self._owners[1] = self._new_owners(R, 4 * pairs)
        cur, new = self._lists
        args = (pairs, self.PA, self.order, self.anchor_row, X, self.surface_index, new[0],
                new[1], self.cown, new[2], new[3], new[4], *self._owners[1][:6], *cur,
                self.Xb)  # fmt: skip
        self._run(fill_rows, args, parallel, 0)
        self._lists = [new, cur]
        self._owners = self._owners[::-1]
        known = self.par[P_SELF] == 0  # (then the grid's build made the bodies' boxes at X)
        if known:
            self.dbox[:] = self.boxes
        allowance(X, self.surface_index, self.body_of, self.dbox, self.near, self.distance,
                  self.reach - self.distance, self.allow, known)  # fmt: skip
        self.builds += 1
        self.stale = False
        half = 0.5 * (self.reach - self.distance) * HALF_SKIN_MARGIN
        check = (self.body_rows, self.Xb, self.dbox, self.allow, self.par[P_SELF] != 0,
                 half * half)  # fmt: skip
        self._args = (check, (self.fpar, *self._lists[0], *self._owners[0], self.total))

    def with_external(self, X, V, f_ext, parallel: bool) -> np.ndarray:
        """``f_ext + contact forces at (X, V)`` in :attr:`total` (returned). The pair list is
        rebuilt first when two bodies may have moved relative to each other by more than the
        skin since its build (:func:`moved_beyond`; on one thread inside the force kernel's
        call, :func:`.contact.contact_step`, which also copies ``f_ext``).
        ``parallel``: on the thread count a :class:`ThreadTuner` picks from measured times,
        else one thread."""
        self.par[P_H] = self.h
        single = numba.config.NUMBA_NUM_THREADS == 1  # (no tuner: one pass over the rows)
        one = self.fused and single  # (and one call)
        if not self.stale:
            check, tail = self._args  # (built with the list: ~2 us a call less)
            if not one and moved_beyond(X, self.surface_index, *check):
                self.stale = True
            elif self._run(contact_step, (one, single, *check, f_ext, self.surface_index, X,
                                          V, *tail), parallel):  # fmt: skip
                self.stale = True
        if self.stale:
            self._rebuild(X, parallel)
            check, tail = self._args
            self._run(contact_step, (False, single, *check, f_ext, self.surface_index, X, V,
                                     *tail), parallel)  # fmt: skip
        return self.total

    def _run(self, kernel, args, parallel: bool, steps: int = 1):
        """A parallel kernel through the tuner; on a one-thread process straight (the tuner's
        thread and chunk settings cost ~10 us a call, 5 % of a 16,000-particle substep)."""
        if numba.config.NUMBA_NUM_THREADS == 1:  # (numba.get_num_threads() costs ~1.3 us)
            return kernel(*args)
        return threads.run_tuned(self.tuner, parallel, kernel, args, PARTICLE_CHUNK, steps)

    def forces(self, X, V) -> np.ndarray:
        """``(3, P)`` contact forces at (X, V) (a new array; tests and diagnostics)."""
        return self.with_external(X, V, np.zeros_like(self.total), False).copy()

    def pairs(self, X) -> tuple[int, float]:
        """(number of pairs in contact, their elastic energy [J]) at X."""
        self._build(X, self.distance)
        e = np.zeros(1)
        n = contact_pairs(X, self.body_of, self.grid, self.geo, self.cid, self.start, self.order,
                          self.par, self.anchor_row, *self._lists[0], e)  # fmt: skip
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
