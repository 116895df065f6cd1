"""The ``vbd`` integrator: backward Euler by Vertex Block Descent, a fixed iteration count.

:class:`VBDSolver` is built from a :class:`~softbody_server.physics.model.Model` and owns its
scratch arrays (float64, whatever the state's dtype). :meth:`VBDSolver.step` advances
``state_in`` by ``h`` into ``state_out``:

1. inertial target ``y = x + h v + h^2 (g + F/m)`` for every active (alive, unpinned) particle;
2. initial guess ``x + h v + h^2 a~`` (VBD's adaptive start: gravity only to the extent the
   particle accelerated along it last step, so a resting body starts at rest);
3. ``iterations`` colour-ordered sweeps of per-particle 3x3 Newton steps (``kernels``);
4. a body touching nothing (no contact, no pin) is moved by the rigid motion that best fits
   ``y`` (mass-weighted Kabsch): internal forces then exert no net force or torque whatever the
   iteration count, exactly as at convergence (see :func:`rigid_fit`);
5. ``v = (x - x_t) / h``, the speed clamp as the explicit kernels apply it.

Topology changes (cuts, a new neighbourhood) rebuild the colouring and the CSR spring table
from ``model.springs`` (numpy, no factorisation: 8000 particles in a few ms); a live ``k``,
``b``, mass or ``dt`` change costs nothing, as every coefficient is read at each step.
"""

from __future__ import annotations

import time

import numba
import numpy as np

from softbody_server.physics.solvers.momentum import rigid_fit
from softbody_server.physics.solvers.vbd.contacts import SweepContacts
from softbody_server.physics.solvers.vbd.grid import build_grid, refresh_grid
from softbody_server.physics.solvers.vbd.kernels import energy_change, grid_sweep_kernel

DEFAULT_ITERATIONS = 10
# Chebyshev acceleration's spectral radius (0 = off): measured on the 8^3 drop at 10 sweeps,
# rho = 0.9 let the resting block creep and tilt (2 mm), 0.95 made energy (5,000 J)
CHEBYSHEV_RHO = 0.0
FRICTION_EPS_V = 1e-3  # [m/s] below this tangential speed on the floor, friction sticks
# particles: below this one thread. A step is 80 parallel loops (8 colours x 10 sweeps), each
# ending at a barrier; on this shared 2-core machine one probe of two threads at 16^3 took
# 1,250 ms against 7.5 ms for one thread (load 4; scripts/bench_stiff.py's 1.9 s impact frame),
# and one thread meets the real-time targets up to 20^3, so two threads are tried only on
# bodies that one thread cannot step in a frame anyway
PARALLEL_FROM = 30000
MAX_ROUNDS = 4  # the energy guard: at most this many times ``iterations`` sweeps per step


class ThreadChoice:
    """One thread or all for the sweeps, from the median per-step time of each.

    A step is ~80 parallel loops (8 colours x 10 sweeps), each ending at a barrier; on a shared
    2-core machine a two-thread step then waits for a descheduled thread dozens of times (20^3
    under load: about 1 s per step against 30 ms on one thread). So one thread is tried first,
    the other count once per probe, and every probe the other count loses doubles the time to
    the next one (64 steps at first, at most 8192): a loaded machine costs one slow step in
    minutes, not every second.
    """

    KEEP = 7

    def __init__(self):
        n = numba.get_num_threads()
        self.options = (1, n) if n > 1 else (1,)
        self.samples = {t: [] for t in self.options}
        self.calls = 0
        self.every = 64
        self.next_probe = 4  # after three one-thread samples (the first call, which may
        # compile or load the kernel, is not recorded)

    def best(self) -> int:
        med = {t: float(np.median(v)) for t, v in self.samples.items() if v}
        return min(med, key=med.get) if med else self.options[0]

    def choose(self) -> int:
        self.calls += 1
        if len(self.options) == 1 or len(self.samples[1]) < 2:
            return 1
        if self.calls >= self.next_probe:
            best = self.best()
            self.next_probe = self.calls + self.every
            return next(t for t in self.options if t != best)
        return self.best()

    def record(self, threads: int, seconds: float) -> None:
        if self.calls <= 1:
            return
        best = self.best()
        v = self.samples[threads]
        v.append(seconds)
        if len(v) > self.KEEP:
            del v[0]
        if (
            threads != best
            and self.samples[best]
            and seconds > float(np.median(self.samples[best]))
        ):
            self.every = min(2 * self.every, 8192)
            self.next_probe = self.calls + self.every


def colouring(particle_grid: np.ndarray, active: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The lattice's 8 colours by coordinate parity: ``(colour_ptr (9,) int64, order (A,)
    int32)``, active particles grouped by colour, in index order within a colour. Lattice
    neighbours differ by one in at least one coordinate, so no spring joins one colour."""
    g = np.asarray(particle_grid, np.int64) & 1
    colour = g[:, 0] | (g[:, 1] << 1) | (g[:, 2] << 2)
    idx = np.nonzero(active)[0]
    c = colour[idx]
    sort = np.argsort(c, kind="stable")
    order = idx[sort].astype(np.int32)
    ptr = np.zeros(9, np.int64)
    ptr[1:] = np.cumsum(np.bincount(c, minlength=8))
    return ptr, order


def spring_table(P: int, springs: np.ndarray, rest: np.ndarray, kscale: np.ndarray):
    """CSR of the springs in both directions: ``rowptr (P+1,) int64, col (E,) int32, rest (E,),
    kscale (E,)``."""
    s = np.asarray(springs, np.int64).reshape(-1, 2)
    src = np.concatenate([s[:, 0], s[:, 1]])
    dst = np.concatenate([s[:, 1], s[:, 0]])
    r = np.concatenate([rest, rest]).astype(np.float64)
    ks = np.concatenate([kscale, kscale]).astype(np.float64)
    order = np.argsort(src, kind="stable")  # rows by particle; springs arrive sorted by (i, j)
    rowptr = np.zeros(P + 1, np.int64)
    rowptr[1:] = np.cumsum(np.bincount(src, minlength=P))
    return rowptr, dst[order].astype(np.int32), r[order], ks[order]


def take_kinetic_energy(V: np.ndarray, X: np.ndarray, sel: np.ndarray, mass: float, de: float):
    """Lower the kinetic energy of ``V[:, sel]`` by ``de`` [J] (equal masses ``mass``): the
    velocity field minus its rigid part (centre-of-mass velocity + the rotation with the same
    angular momentum about the centre of mass, at positions ``X``) is scaled down, keeping
    momentum and angular momentum; if that part holds less than ``de``, everything is."""
    v = V[:, sel]
    r = X[:, sel] - X[:, sel].mean(axis=1, keepdims=True)
    vbar = v.mean(axis=1, keepdims=True)
    L = np.cross(r.T, (v - vbar).T).sum(axis=0)
    inertia = (r * r).sum() * np.eye(3) - r @ r.T
    try:
        w = np.linalg.solve(inertia, L)
    except np.linalg.LinAlgError:
        w = np.zeros(3)
    rigid = vbar + np.cross(w, r.T).T
    dfm = v - rigid
    ke_def = 0.5 * mass * float((dfm * dfm).sum())
    if ke_def >= de:
        V[:, sel] = rigid + np.sqrt(max(0.0, 1.0 - de / ke_def)) * dfm
    else:
        ke = 0.5 * mass * float((v * v).sum())
        V[:, sel] = v * np.sqrt(max(0.0, 1.0 - de / ke)) if ke > 0 else 0.0


class VBDSolver:
    """Backward Euler by Vertex Block Descent on one model (see the module docstring).

    ``iterations``: sweeps per step; ``rho``: Chebyshev acceleration (0 = off).
    """

    def __init__(self, model, *, iterations: int = DEFAULT_ITERATIONS, rho: float = CHEBYSHEV_RHO):
        self.iterations = int(iterations)
        self.rho = float(rho)
        self.last_contacts = 0
        self.last_rounds = 0
        self.last_gain = 0.0
        self.energy_clamps = 0  # steps whose excess energy was taken out of the velocities
        self.rebuild_ms = 0.0
        self._key = None
        self._threads = ThreadChoice()
        self._contacts = SweepContacts()
        self.update(model)

    # -- topology ---------------------------------------------------------------------------

    def update(self, model) -> bool:
        """Rebuild the colouring and spring table if the model's topology changed."""
        key = (id(model), id(model.springs), model.springs.shape[0], id(model.frozen),
               int(model.frozen.sum()))  # fmt: skip
        if key == self._key:
            return False
        t0 = time.perf_counter()
        P = model.particle_count
        self.model = model
        active = ~model.frozen.astype(bool)
        self.active = active
        # index of the active particles: a slice (views, no copies) when all are active
        self.sel = slice(None) if active.all() else active
        self.inactive = None if active.all() else ~active
        self.any_active = bool(active.any())
        # one translation group per body (see kernels._translate)
        part_of = np.zeros(P, np.int32)
        for gi, part in enumerate(model.parts):
            part_of[part.particle_start : part.particle_start + part.particle_count] = gi
        self.ngroups = max(len(model.parts), 1)
        self.T = np.zeros((self.ngroups, 8))
        self.hold = np.zeros(self.ngroups, np.uint8)  # bodies the translation step leaves
        grid = getattr(self, "grid", None)
        if grid is None or not refresh_grid(grid, model, active, part_of):
            self.grid = build_grid(model, active, part_of)
        self.C = np.zeros(max(self.grid.order.shape[0], 1), np.int64)
        Q = self.grid.size
        if getattr(self, "Xq", None) is None or self.Xq.shape[1] != Q:
            zq = lambda: np.zeros((3, Q))  # noqa: E731
            self.Xq, self.Xtq, self.Yq, self.X1q, self.X2q = zq(), zq(), zq(), zq(), zq()
            self.lamq = np.zeros(Q)
        vb = int(self.grid.vb)
        if getattr(self, "scratch", None) is None or self.scratch.shape != (max(Q // vb, 1), 9, vb):
            self.scratch = np.zeros((max(Q // vb, 1), 9, vb))
        self.alive = model.alive.copy()
        if getattr(self, "_extent_of", None) is not model.rest_positions:
            self._extent_of = model.rest_positions
            self.extent = float(np.ptp(model.rest_positions, axis=0).max()) if P else 0.0
        self.pinned_alive = bool((model.pinned & model.alive).any())
        if getattr(self, "X", None) is None or self.X.shape[1] != P:
            z = lambda: np.zeros((3, P))  # noqa: E731
            self.X, self.Xt, self.Vt, self.Y = z(), z(), z(), z()
            self.Vprev = z()
        self.parallel = P >= PARALLEL_FROM
        self._key = key
        self.rebuild_ms = 1e3 * (time.perf_counter() - t0)
        return True

    def _volume_args(self, vol) -> tuple:
        """``(on, vpc, vcells, vMinv, vcoef, vS)``: the sweep kernel's volume arguments in the
        grid's order (``grid.SweepGrid``): ``vpc (Q, 8)`` the cells of each slot (padding: -1),
        ``vcells (C, 8)`` the corners as slots; float64 copies, made once per term and grid."""
        if vol is None:
            if getattr(self, "_no_vol", None) is None:
                self._no_vol = (False, np.full((1, 8), -1, np.int32), np.zeros((1, 8), np.int32),
                                np.zeros((1, 3, 3)), np.zeros(1), np.zeros((8, 3)))  # fmt: skip
            return self._no_vol
        gr = self.grid
        key = (vol, gr.perm)
        cached = getattr(self, "_vol_key", None)
        if cached is None or cached[0] is not vol or cached[1] is not gr.perm:
            self._vol_key = key
            vpc = np.full((gr.size, 8), -1, np.int32)
            vpc[gr.real] = vol.particle_cells[gr.perm[gr.real]]
            vcells = gr.inv[vol.cells].astype(np.int32)
            self._vol = (True, vpc, vcells, vol.Minv.astype(np.float64),
                         vol.coef.astype(np.float64), vol.signs.astype(np.float64))  # fmt: skip
        return self._vol

    def _gain(self, X, Xt, act, h, mass, ke0, e_ext, k) -> tuple[float, float]:
        """(energy made by the step [J], its kinetic energy [J]) with ``v = (x - x_t) / h``:
        kinetic + spring (+ volume) change minus the external forces' work (gravity
        included)."""
        m = self.model
        d = X[:, act] - Xt[:, act]
        ke = 0.5 * mass / (h * h) * float((d * d).sum())
        spring = energy_change(Xt, X, m.springs, m.rest_length, m.stiffness_scale, k)
        vol = getattr(self, "_vol_now", None)
        if vol is not None:
            spring += vol.energy(X) - vol.energy(Xt)
        if self._cterm is not None:
            spring += self._contacts.energy(self._cterm, X) - self._ec0
        return ke - ke0 + spring - float((e_ext[:, act] * d).sum()), ke

    def _sweep(self, sweeps, args) -> None:
        if self.parallel:
            threads = self._threads.choose()
            before = numba.get_num_threads()
            numba.set_num_threads(min(threads, before))
            try:
                t0 = time.perf_counter()
                self.last_contacts = sweeps(*args)
                self._threads.record(threads, time.perf_counter() - t0)
            finally:
                numba.set_num_threads(before)
        else:
            # the parallel variant on one thread: its code runs faster than the serial
            # variant's (12^3, 10 sweeps: 1.46 against 1.83 ms)
            before = numba.get_num_threads()
            numba.set_num_threads(1)
            try:
                self.last_contacts = sweeps(*args)
            finally:
                numba.set_num_threads(before)

    # -- step -------------------------------------------------------------------------------

    def step(self, state_in, state_out, h: float, *, k: float, b: float, mass: float,
             gravity, global_force, drag: float, vmax: float, floor,
             volume=None, contacts=None) -> None:  # fmt: skip
        """One backward-Euler step of ``h`` [s] from ``state_in`` into ``state_out``.

        ``k`` [N/m], ``b`` [N s/m] spring damping, ``mass`` [kg] per particle, ``gravity`` (3,)
        [m/s^2], ``global_force`` (3,) [N] per particle (``state_in.f_ext`` adds the local
        forces), ``drag`` [N s/m], ``vmax`` [m/s] (0 = no clamp), ``floor`` ``(height [m],
        friction)`` or None. Frozen particles keep their position and get zero velocity.
        ``volume``: the volume term (``physics.volume.VolumeTerm``) in the minimised potential
        (its force and Hessian in each particle's Newton step), or None.
        """
        self.update(self.model)
        X, Xt, Y = self.X, self.Xt, self.Y
        act = self.sel
        acc = np.asarray(gravity, np.float64) + np.asarray(global_force, np.float64) / mass
        floor_on = floor is not None
        fy = float(floor[0]) if floor_on else 0.0
        mu = float(floor[1]) if floor_on else 0.0
        self._start(state_in, h, acc, mass, floor_on, fy)
        gr = self.grid
        np.take(Xt, gr.gather, axis=1, out=self.Xtq)
        np.take(Y, gr.gather, axis=1, out=self.Yq)
        if self.rho > 0.0:
            np.take(X, gr.gather, axis=1, out=self.X1q)
        vargs = self._volume_args(volume)
        con = self._contacts.args(contacts, gr, h)
        self._cterm = contacts
        self._ec0 = self._contacts.energy(contacts, Xt)
        sweeps = grid_sweep_kernel(True, gr.uniform, float(b) > 0.0, vargs[0], contacts is not None)
        args = (self.Xq, self.Xtq, self.Yq, gr.blk_ptr, gr.run_ptr, gr.runs, gr.bits,
                gr.slot_rest, gr.rest, gr.kscale, gr.active, float(k), float(b) / h,
                mass / (h * h), drag / h, floor_on, fy, mu, FRICTION_EPS_V * h, self.iterations,
                self.rho, self.X1q, self.X2q, self.lamq, gr.order, gr.group,
                0 if self.pinned_alive else self.ngroups, self.T, self.C, self.scratch,
                *vargs[1:], self.hold, con)  # fmt: skip
        self._vol_now = volume
        # the energy guard: an unconverged step can create energy (an edge impact of a spinning
        # stiff block, 10 sweeps: 9.8 J from 2.1 J); backward Euler converged cannot, so while
        # the step's total energy exceeds the old one plus the external work, sweep on
        e_ext = mass * (acc[:, None] + state_in.f_ext / mass)  # (3, P) [N] (gravity included)
        ke0 = 0.5 * mass * float((self.Vt[:, act] ** 2).sum())
        # tolerance: 1e-6 of the kinetic energy plus the external load's energy over the body
        load = float(np.sqrt((e_ext[:, act] ** 2).sum(axis=0)).sum())
        tol = 1e-6 * (ke0 + load * self.extent) + 1e-12
        self.last_rounds = 0
        for _ in range(MAX_ROUNDS):
            np.take(X, gr.gather, axis=1, out=self.Xq)
            self._sweep(sweeps, args)
            X[:, gr.perm[gr.real]] = self.Xq[:, gr.real]
            self.last_rounds += 1
            if self.last_contacts == 0 and not self.pinned_alive and self.any_active:
                # touching nothing: make the internal forces' net force and torque exactly
                # zero, unless the fitted motion would enter the floor (it is about to touch it)
                fit = X.copy()
                rigid_fit(fit, Y, act)
                if not floor_on or float(fit[1, act].min()) >= fy:
                    np.copyto(X, fit)
            gain, ke = self._gain(X, Xt, act, h, mass, ke0, e_ext, float(k))
            if gain <= tol:
                break
        if gain > tol and gain > ke:
            gain, ke = self._back_off(h, mass, ke0, e_ext, float(k), tol)
        self._finish(state_out, h, mass, gain, ke, tol, vmax)

    def _start(self, state_in, h: float, acc, mass: float, floor_on: bool, fy: float) -> None:
        """The step's inertial target ``Y`` and initial guess ``X`` (``Xt, Vt``: the state in)."""
        X, Xt, Vt, Y = self.X, self.Xt, self.Vt, self.Y
        act = self.sel
        np.copyto(Xt, state_in.x)
        np.copyto(Vt, state_in.v)
        # y = x + h v + h^2 (g + F/m)
        np.multiply(Vt, h, out=Y)
        Y += Xt
        Y += (h * h) * (acc[:, None] + state_in.f_ext / mass)
        # start: the inertial target when the body touches nothing (exact in free fall);
        # otherwise VBD's adaptive start, with one factor for the whole body (a per-particle
        # factor would start the solve from a deformed shape): the external acceleration only
        # as far as the body really accelerated along it last step (resting starts at rest)
        a_ext = acc[:, None] + state_in.f_ext[:, act] / mass  # (3, A) [m/s^2]
        g2 = float((a_ext * a_ext).sum())
        free = not self.pinned_alive and (not floor_on or float(Y[1, act].min(initial=np.inf)) > fy)
        along = 1.0
        if not free and g2 > 0.0:
            a_prev = (Vt[:, act] - self.Vprev[:, act]) / h
            along = float(np.clip((a_ext * a_prev).sum() / g2, 0.0, 1.0))
        X[...] = Xt + h * Vt
        if g2 > 0.0:
            X[:, act] += (h * h * along) * a_ext
        if floor_on and self.any_active:
            # no particle starts below the floor: the guess's vertical motion is scaled back as
            # a whole (a per-particle clamp would start from springs squashed to zero length)
            dy = X[1, act] - Xt[1, act]
            down = dy < 0.0
            if down.any():
                room = np.maximum(Xt[1, act][down] - fy, 0.0) / -dy[down]
                s = min(1.0, float(room.min()))
                if s < 1.0:
                    X[1] = Xt[1] + s * (X[1] - Xt[1])
        if self.inactive is not None:
            X[:, self.inactive] = Xt[:, self.inactive]

    def _back_off(self, h, mass, ke0, e_ext, k, tol) -> tuple[float, float]:
        """The excess is in the springs (an edge impact not resolved in MAX_ROUNDS): back off
        along the step, x_t + alpha (x - x_t), to where the springs hold no excess (alpha = 0
        always does: the old positions at rest); bisection on alpha. Returns ``_gain``'s pair."""
        X, Xt, act = self.X, self.Xt, self.sel
        step = X - Xt
        lo, hi = 0.0, 1.0
        for _ in range(12):
            mid = 0.5 * (lo + hi)
            np.multiply(step, mid, out=X)
            X += Xt
            g, e = self._gain(X, Xt, act, h, mass, ke0, e_ext, k)
            if g <= e + tol:
                lo = mid
            else:
                hi = mid
        np.multiply(step, lo, out=X)
        X += Xt
        self.energy_clamps += 1
        return self._gain(X, Xt, act, h, mass, ke0, e_ext, k)

    def _finish(self, state_out, h, mass, gain, ke, tol, vmax) -> None:
        """``v = (x - x_t) / h``, the remaining excess energy taken out, the clamp, the output."""
        X, Xt, act = self.X, self.Xt, self.sel
        V = (X - Xt) / h
        if self.inactive is not None:
            V[:, self.inactive] = 0.0
        if gain > tol and ke > 0.0:
            # still above after MAX_ROUNDS: take the excess out of the new kinetic energy
            # (bounded cost per step; the state stays finite and no energy is created), out of
            # the deformation's part first, so that momentum and angular momentum are kept
            take_kinetic_energy(V, X, act, mass, gain)
            self.energy_clamps += 1
        self.last_gain = max(gain, 0.0)
        if vmax > 0.0:
            sp = np.sqrt((V * V).sum(axis=0))
            over = sp > vmax
            if over.any():
                V[:, over] *= vmax / sp[over]
                X[:, over] = Xt[:, over] + h * V[:, over]
        if self.inactive is not None:
            X[:, self.inactive] = Xt[:, self.inactive]
        np.copyto(self.Vprev, V)
        state_out.x[...] = X
        state_out.v[...] = V
        np.copyto(state_out.x_prev, state_out.x)
