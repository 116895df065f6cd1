"""``implicit-euler``: backward Euler, one Newton step solved by matrix-free Jacobi-preconditioned
conjugate gradients (Baraff & Witkin 1998); stable at dt = 10 ms with k = 1e5 N/m, m = 1 g.

The volume term (``[effects.volume]``) is inside the solve: its Gauss-Newton Hessian
``kappa V0 g g^T`` per cell (``g = dJ/dx``) is part of the matrix, its force of the right-hand
side, so its stiffness is treated implicitly like the springs' (in both PCGs: the parallel
slot-table one gathers it per particle from each cell's scalar, :mod:`.volume_slots`). So are the
body-body contacts (``[effects.collisions]``): their penalty's Gauss-Newton block
``k_c n n^T`` (and a sticking anchor's ``k_t (I - n n^T)``) per pair in contact, gathered per
particle from the pair list, with an active set on the end-of-step force (:mod:`.pairs`):
backward Euler for contacts stiffer than the material, so their stiffness costs no substeps,
lagged (no numerical dissipation) for the others.

Per step: constraints (pins, floor contacts) filter the system (:mod:`.kernels`), the PCG solves
``(M + h B + h² K) dv = h (f + h K v)`` from a warm start (the previous step's dv), particles the
step would carry through the floor become constraints and the system is solved again, Coulomb
friction is added and re-solved, further Newton iterations follow only for large strains, and a
body touching nothing is given its closest rigid motion (momentum kept at any tolerance).
"""

from __future__ import annotations

import numba
import numpy as np

from softbody_server.physics.kernels import springs as kn
from softbody_server.physics.kernels.threads import CHUNK
from softbody_server.physics.solvers.base import Solver, StepArrays, acceleration, post
from softbody_server.physics.solvers.implicit_euler import kernels as be
from softbody_server.physics.solvers.implicit_euler.newton import Merit, line_search
from softbody_server.physics.solvers.implicit_euler.pairs import ContactTables, in_solve, lag
from softbody_server.physics.solvers.implicit_euler.volume_slots import corner_table
from softbody_server.physics.state import State
from softbody_server.physics.volume import volume_jacobians

NEWTON_MAX = 4  # extra Newton iterations of the implicit step (only when the first is poor)
NEWTON_TOL = 1e-2  # velocity residual, relative to the step's velocity change
NEWTON_STRAIN = 0.05  # iterate only when some spring's length changes more than this per step

# threads from which the slot-table parallel PCG beats the serial per-spring one: it re-evaluates
# every spring's axis from both ends in each product, 4.3x the per-spring kernel's work (16^3
# stiff block, one thread: 2.75 vs 0.63 ms per iteration), and on a shared 2-core machine its
# five barriers per iteration each wait for a descheduled thread (16^3: 289 iterations took
# 3-24 s per frame). This was the 16^3 anomaly: 733 ms per frame there, against 274 ms at 20^3.
IMPLICIT_PARALLEL_THREADS = 8


class ImplicitEuler(Solver):
    """Backward Euler by filtered PCG. Scratch: float64 ``(3, P)`` work arrays (:meth:`_scratch`),
    the per-spring axis tables of the serial PCG (sized by the spring count), and the warm start
    :attr:`prev` (the last step's velocity change, kept across cuts: indices are stable)."""

    name = "implicit-euler"

    def __init__(self, model):
        super().__init__(model)
        self.P = -1  # particle count the (3, P) scratch is sized for
        self.prev: np.ndarray | None = None  # (3, P) warm start [m/s]
        self.spring_tables: tuple | None = None  # U (S, 3), CA (S,), CI (S,) of the serial PCG
        self.newton_dtype = None  # dtype of the Newton iterations' state-dtype arrays (None: none)
        self.contacts = ContactTables()  # the body-body contacts' part of the matrix

    def _scratch(self, x: np.ndarray) -> None:
        P = x.shape[1]
        if P != self.P:
            self.P = P
            # x64, v64, f64, dv, D, R, Z, Pd, AP, free
            self.work = [np.zeros((3, P)) for _ in range(10)]
            self.contact_vn = np.zeros(P)  # (P,) normal velocity of each floor contact [m/s]
            self.friction = np.zeros((3, P))  # (3, P) the floor's friction force [N]
            self.newton64 = [np.zeros((3, P)) for _ in range(8)]  # xk, fres, delta, D..AP
            self.zeros = np.zeros((3, P))
            self.acc = np.empty_like(x)
            self.newton_dtype = None
        if self.acc.dtype != x.dtype:
            self.acc = np.empty_like(x)
        if self.newton_dtype is None or self.newton_dtype != x.dtype:
            self.newton = [np.empty((3, P), x.dtype) for _ in range(3)]  # xt, vt, acc
            self.newton_dtype = x.dtype

    def one(self, s: State, o: State, a: StepArrays, h: float) -> None:
        """Backward Euler, one Newton step by filtered PCG."""
        m = a.model
        self._scratch(s.x)
        x64, v64, f64, dv, D, R, Z, Pd, AP, free = self.work
        acc = self.acc
        np.copyto(x64, s.x)
        np.copyto(v64, s.v)
        # forces at (x, v) [N]: the acceleration kernel times m (gravity enters as m g)
        acceleration(a, s.x, s.v, s.f_ext, acc)
        self._contact_tables(a, s.x, s.v, h)
        mass = 1.0 / float(a.c[kn.C_INV_M])
        np.multiply(acc, mass, out=f64)
        fl = a.floor
        mu = float(fl[1]) if fl else 0.0
        vn = self.contact_vn
        be.be_constraints(
            x64, v64, acc, m.frozen, float(h), fl is not None, fl[0] if fl else 0.0, free, dv, vn
        )
        drag = float(a.c[kn.C_DRAG]) if a.effects.drag else 0.0
        b = float(a.c[kn.C_B]) if a.effects.damping else 0.0
        # warm start: the previous step's velocity change on free entries (exact in free fall,
        # close for smooth motion); constrained entries keep their prescribed values
        prev = self.prev
        if prev is None or prev.shape != dv.shape:
            prev = self.prev = np.zeros_like(dv)
            prev[...] = np.asarray(a.c[kn.C_GX : kn.C_GZ + 1], np.float64)[:, None] * h
            if not a.effects.gravity:
                prev.fill(0.0)
        dv += free * prev
        solve = self._solve_fn(a)
        args = (x64, v64, f64, free, mass, float(h), b, drag, dv, D, R, Z, Pd, AP)
        self.last_iterations = solve(*args)
        # particles the step would carry through the floor become constraints that land them
        # exactly on it (v+_y = (floor - y) / h), and body-body pairs enter or leave the matrix
        # as their end-of-step force would push or pull (pairs.contact_active_set); the system
        # is solved again (warm start): the springs respond implicitly instead of a projection
        # injecting energy
        for _ in range(3):
            changed = self.contacts.active_set(v64, dv, f64)
            if fl is not None:
                changed += be.be_new_contacts(x64, v64, dv, free, float(h), float(fl[0]), vn)
            if changed == 0:
                break
            self.last_iterations += solve(*args)
        fr = self.friction
        fr.fill(0.0)
        if fl is not None and mu > 0:
            # Coulomb: kinetic friction against the frictionless motion, re-solved implicitly;
            # contacts the friction would reverse stick instead (and are solved once more)
            if be.be_friction_forces(v64, dv, free, vn, mu, mass, float(h), f64, fr):
                self.last_iterations += solve(*args)
                if be.be_stick_reversed(v64, dv, free, f64, fr):
                    self.last_iterations += solve(*args)
        np.copyto(prev, dv)
        v64 += dv
        self._newton(a, s, x64, v64, free, mass, float(h), b, drag, solve)
        self._conserve_momentum(a, s, x64, v64, free, mass, float(h))
        o.v[...] = v64
        o.x[...] = x64 + h * v64
        post(a, o)

    def _contact_tables(self, a: StepArrays, x, v, h: float) -> None:
        """The contacts' matrix coefficients at the (x, v) the forces were just evaluated at,
        for contacts stiffer than the material (:func:`.pairs.in_solve`)."""
        term = next((t for t in a.terms if t.kind == "contacts"), None)
        k = float(a.c[kn.C_K])
        if term is not None and in_solve(term.stiffness, k):
            self.contacts.update(term, x, v, h, lag(term.stiffness, k))
        elif self.contacts.args[0].shape[0]:
            self.contacts = ContactTables()

    def _conserve_momentum(self, a: StepArrays, s: State, x64, v64, free, mass, h) -> None:
        """A body touching nothing (no pin, no contact: every live entry free): replace the step
        by its rigid motion closest to the inertial target ``y = x + h v + h^2 F_ext / m``
        (:func:`~softbody_server.physics.solvers.momentum.rigid_fit`), so that the springs exert
        no net force or torque whatever the PCG tolerance (at 1e-3 a free 5^3 body with random
        velocities gained 67 % of its momentum in 1 s; now round-off)."""
        alive = a.model.alive
        if not alive.any() or float(free[:, alive].min()) < 1.0:
            return
        from softbody_server.physics.solvers.momentum import rigid_fit

        c = a.c
        e = a.effects
        acc = np.zeros(3)
        if e.gravity:
            acc += np.asarray(c[kn.C_GX : kn.C_GZ + 1], np.float64)
        if e.global_force:
            acc += np.asarray(c[kn.C_FX : kn.C_FZ + 1], np.float64) / mass
        y = x64 + h * s.v.astype(np.float64) + (h * h) * acc[:, None]
        if e.local_force:
            y += (h * h / mass) * s.f_ext
        xp = x64 + h * v64
        rigid_fit(xp, y, alive)
        if a.floor is not None and float(xp[1, alive].min()) < float(a.floor[0]):
            return  # the fitted motion would enter the floor: it is about to touch it
        np.subtract(xp, x64, out=v64)
        v64 /= h

    def _solve_fn(self, a: StepArrays):
        """``solve(X, V, F, free, mass, h, b, drag, DV, D, R, Z, Pd, AP) -> iterations``: the
        parallel slot-table PCG for big bodies on many threads, else the serial per-spring one;
        both carry the volume term (its Gauss-Newton Hessian at the solve's ``X``)."""
        m = a.model
        k = float(a.c[kn.C_K])
        rtol = float(a.implicit_rtol)
        max_iter = int(a.implicit_max_iterations)
        vol = a.volume
        vt, jac = self._volume_tables(vol)

        def jacobians(X, h):
            if vol is not None:
                volume_jacobians(X, vol.cells, vol.live, *jac[:3], h * h, vt[1], vt[2], jac[3])

        parallel = a.parallel and numba.get_num_threads() >= IMPLICIT_PARALLEL_THREADS
        if parallel and vt[3] is not None:
            par = be.be_solver(True)
            topo = (m.slot_neighbour, m.slot_rest.astype(np.float64),
                    m.slot_rest_table.astype(np.float64),
                    m.slot_stiffness_table.astype(np.float64), not m.uniform)  # fmt: skip

            def solve(X, V, F, free, mass, h, b, drag, DV, D, R, Z, Pd, AP):
                jacobians(X, h)
                with numba.parallel_chunksize(CHUNK):
                    return par(X, V, F, *topo, free, k, b, mass, h, drag, rtol, max_iter,
                               DV, D, R, Z, Pd, AP, *vt, *self.contacts.args)  # fmt: skip

            return solve
        S = m.spring_count
        if self.spring_tables is None or self.spring_tables[0].shape[0] != S:
            self.spring_tables = (np.zeros((S, 3)), np.zeros(S), np.zeros(S))
        U, CA, CI = self.spring_tables

        def solve(X, V, F, free, mass, h, b, drag, DV, D, R, Z, Pd, AP):
            jacobians(X, h)
            return be.be_solve_springs(X, V, F, m.springs, m.rest_length, m.stiffness_scale,
                                       free, k, b, mass, h, drag, rtol, max_iter, DV, D, R, Z,
                                       Pd, AP, U, CA, CI, vt[0], vt[1], vt[2],
                                       *self.contacts.args)  # fmt: skip

        return solve

    def _volume_tables(self, vol) -> tuple:
        """``(cells (L, 8), Gv (L, 8, 3), W (L,), vpc (8, P), T (L,))`` float64 tables of the
        volume term's live cells for the PCGs (empty without the term; ``vpc`` is None when the
        cells cannot be gathered per corner, :func:`.volume_slots.corner_table`) and ``(Minv,
        coef, signs, JM1)`` for :func:`~softbody_server.physics.volume.volume_jacobians`."""
        key = id(vol)
        if getattr(self, "_vol_key", None) != key:
            self._vol_key = key
            if vol is None:
                self._vol = ((np.zeros((0, 8), np.int32), np.zeros((0, 8, 3)), np.zeros(0),
                              np.zeros((0, 0), np.int32), np.zeros(0)), ())  # fmt: skip
            else:
                L = vol.live.shape[0]
                cells = np.ascontiguousarray(vol.cells[vol.live])
                vpc = corner_table(cells, vol.particle_cells.shape[0])
                self._vol = ((cells, np.zeros((L, 8, 3)), np.zeros(L), vpc, np.zeros(L)),
                             (vol.Minv.astype(np.float64), vol.coef.astype(np.float64),
                              vol.signs.astype(np.float64), np.zeros(L)))  # fmt: skip
        return self._vol

    def _newton(self, a, s, x0, v, free, mass, h, b, drag, solve) -> None:
        """Further Newton iterations on ``g(v) = M (v - v0) - h f(x0 + h v, v) = 0`` while the
        velocity residual ``h |g| / (h m)`` exceeds ``NEWTON_TOL`` of the velocity change: the
        first (Baraff-Witkin) step linearises at x0, which under a huge force (1000 N on one
        10 g particle) overshoots and creates energy. Steps whose springs change length by less
        than ``NEWTON_STRAIN`` of the rest length (almost all) skip this entirely. Each step is
        searched along until the step's incremental potential decreases (:mod:`.newton`; not
        with body-body contacts), so the iterations never climb it."""
        m = a.model
        xt, vt, acc = self.newton
        xk, fres, delta, D, R, Z, Pd, AP = self.newton64
        v0 = s.v.astype(np.float64)
        zeros = self.zeros
        sp = m.springs
        if sp.shape[0] == 0:
            return
        # the linearisation is only poor when springs change length a lot within the step
        dvs = v[:, sp[:, 1]] - v[:, sp[:, 0]]
        if h * float(np.sqrt((dvs * dvs).sum(axis=0)).max() / m.rest_length.min()) < NEWTON_STRAIN:
            return
        merit = Merit.make(a, s, x0, v0, mass, h, b, drag, self.friction)
        if merit is not None:
            # the first (linearised) step from v0, on the free entries: kept when it decreases
            # Phi, else searched along (constrained entries keep their prescribed values)
            phi = merit(v)
            step = free * (v - v0)
            base = v - step
            phi0 = merit(base)
            if not phi <= phi0:
                _, phi = line_search(merit, base, phi0, step, 0.0, delta)
                np.copyto(v, base)
        for _ in range(NEWTON_MAX):
            np.multiply(v, h, out=xk)
            xk += x0
            xt[...] = xk
            vt[...] = v
            acceleration(a, xt, vt, s.f_ext, acc)
            self._contact_tables(a, xt, vt, h)
            # F' = f(x_k, v_k) - M (v_k - v0) / h on free entries: then A delta = h F'
            np.multiply(acc, mass, out=fres)
            fres += self.friction  # the floor's friction force stays part of the step
            fres -= (mass / h) * (v - v0)
            fres *= free
            change = float(np.abs(v - v0).max()) + 1e-12
            if h * float(np.abs(fres).max()) / mass <= NEWTON_TOL * change:
                return
            delta.fill(0.0)
            self.last_iterations += solve(xk, zeros, fres, free, mass, h, b, drag, delta, D, R, Z,
                                          Pd, AP)  # fmt: skip
            if merit is None:
                v += delta
            else:
                # grad Phi = -h fres, so the step's slope is -h fres . delta (< 0)
                _, phi = line_search(merit, v, phi, delta, -h * float((fres * delta).sum()), xk)
