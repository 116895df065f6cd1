"""The contact term of one model: its scratch, coefficients and anchors
(the model: :mod:`softbody_server.physics.collide`)."""

from __future__ import annotations

import numba
import numpy as np

from softbody_server.physics.collide.contact import contact_forces_parallel, contact_pairs
from softbody_server.physics.collide.grid import build_grid
from softbody_server.physics.collide.slots import (
    ANCHORS,
    CONTACTS,
    G_COUNT,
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
