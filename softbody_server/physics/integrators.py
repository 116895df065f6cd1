"""Integrators, one signature: ``step(arrays, state_in, state_out, h, n=1) -> swapped``.

Each integrator advances ``state_in`` by ``n`` (sub)steps of ``h`` [s], ping-ponging between the
two buffers; it returns True when the result is in ``state_out`` (n odd), False when it is back
in ``state_in``. ``arrays`` is a :class:`StepArrays` bundle the simulator refreshes whenever the
model, parameters or effects change. The fused kernels run all ``n`` substeps in one call.

- ``semi-implicit-euler``: v+ = v + h a(x, v), x+ = x + h v+ (the thesis's "Euler"); fused kernel.
- ``verlet``: x+ = (2 - f) x - (1 - f) x- + h² a (the thesis's form, friction fraction f); fused.
- ``rk4``: classical Runge-Kutta on (x, v), floor contact inside every stage (a unilateral
  constraint with Coulomb friction), clamp as a projection; accuracy reference.
- ``implicit-euler``: backward Euler, one Newton step solved by matrix-free Jacobi-preconditioned
  conjugate gradients (Baraff & Witkin 1998); stable at dt = 10 ms with k = 1e5 N/m, m = 1 g.
- ``vbd``: backward Euler by Vertex Block Descent (Chen et al. 2024), a fixed number of
  colour-parallel sweeps of per-particle 3x3 Newton steps (``physics/solvers/vbd``); the stiff
  solver whose cost is linear in the particle count.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field

import numba
import numpy as np

from softbody_server.params import IMPLICIT, INTEGRATORS  # noqa: F401 (re-exported)
from softbody_server.physics import kernels as kn
from softbody_server.physics.model import Model
from softbody_server.physics.state import State

EXPLICIT = ("semi-implicit-euler", "verlet", "rk4")

# particles: below this the serial kernel is used. Parallel wins on an idle machine from ~500
# particles (13^3: 0.055 vs 0.08 ms), but on a loaded one a two-thread step waits for its slowest
# thread (frames of 60+ ms seen at 500 particles); serial keeps small bodies steady.
SERIAL_BELOW = 3000


@dataclass
class StepArrays:
    """What a kernel launch needs besides the state (rebuilt on model/param/effect changes)."""

    model: Model
    effects: kn.Effects
    c: np.ndarray  # (C_COUNT,) coefficients, model dtype
    scratch: np.ndarray  # (nblocks, 3, BLOCK)
    parallel: bool
    floor: tuple[float, float, float] | None  # (height [m], friction, restitution)
    vmax: float  # [m/s], 0 = off
    implicit_rtol: float = 1e-3
    implicit_max_iterations: int = 200
    last_iterations: int = 0
    work: dict = field(default_factory=dict)
    # force terms, applied in this order: each ``term.with_external(X, V, f, parallel)`` returns
    # ``f`` plus its forces at (X, V) in an array it owns (volume.VolumeTerm, collide.ContactTerm)
    terms: tuple = ()
    # physics.obstacles.ObstacleSet, projected after every substep (its clock: ``time``), or None
    obstacles: object = None

    @property
    def volume(self):
        """The volume term (``[effects.volume]``) among :attr:`terms`, or None."""
        return next((t for t in self.terms if getattr(t, "kind", "") == "volume"), None)


def with_terms(a: StepArrays, x, v, f_ext, h: float):
    """External forces plus every force term's at (x, v) (``f_ext`` itself when none)."""
    f = f_ext
    for t in a.terms:
        t.h = h
        f = t.with_external(x, v, f, a.parallel)
    return f


def project_obstacles(a: StepArrays, o: State, h: float, verlet: bool) -> None:
    """The obstacles' contact rule on the state just written, at the end of a substep of ``h``."""
    obs = a.obstacles
    if obs is not None:
        obs.project(o.x, o.v, o.x_prev, a.model.frozen, h, verlet)


# Parallel loops hand out blocks dynamically, CHUNK blocks at a time: on a shared machine a
# statically split step waits for a descheduled thread's whole half (measured at 47^3 with the
# machine loaded: median 4.1 ms static, 2.5 ms with chunks of 4 blocks; minimum 1.3 ms both).
CHUNK = 4


class ThreadTuner:
    """Chooses 1 or all threads for the parallel step from measured step times.

    On an idle machine two threads halve the step (47^3: 1.3 vs 2.6 ms); on a shared one a
    two-thread step waits at its barrier for a descheduled thread and takes a scheduler quantum
    (47^3 measured at a steady 8.0 ms median, 2.9 ms on one thread). The tuner keeps the median
    of the last few per-substep times of each choice, uses the faster one, and re-measures the
    other for ``TRY`` calls every ``EVERY`` calls, so it follows the machine's load.
    """

    EVERY = 64
    TRY = 3
    KEEP = 7

    def __init__(self, max_threads: int):
        self.options = (max_threads, 1) if max_threads > 1 else (1,)
        self.samples: dict[int, list[float]] = {t: [] for t in self.options}
        self.calls = 0

    def best(self) -> int:
        medians = {t: float(np.median(v)) for t, v in self.samples.items() if v}
        return min(medians, key=medians.get) if medians else self.options[0]

    def choose(self) -> int:
        self.calls += 1
        if len(self.options) == 1:
            return self.options[0]
        for t in self.options:
            if len(self.samples[t]) < self.TRY:
                return t
        best = self.best()
        if self.calls % self.EVERY < self.TRY:
            return next(t for t in self.options if t != best)
        return best

    def record(self, threads: int, seconds: float) -> None:
        v = self.samples[threads]
        v.append(seconds)
        if len(v) > self.KEEP:
            del v[0]


ADAPTIVE_THREADS = True  # False: always numba.get_num_threads() (``softbody bench --threads``)


def run_tuned(tuner: ThreadTuner, parallel: bool, kernel, args, chunk: int, steps: int = 1):
    """``kernel(*args)`` (a parallel kernel) on one thread, or on the thread count ``tuner``
    picks from measured times, with dynamic chunks of ``chunk``; the time per step (the call
    ran ``steps`` of them; 0: not recorded) goes back to the tuner."""
    before = numba.get_num_threads()
    if not parallel:
        threads = 1
    elif ADAPTIVE_THREADS:
        threads = tuner.choose()
    else:
        threads = before
    numba.set_num_threads(min(threads, before))
    try:
        t0 = time.perf_counter()
        with numba.parallel_chunksize(chunk):
            kernel(*args)
        if parallel and ADAPTIVE_THREADS and steps > 0:
            tuner.record(threads, (time.perf_counter() - t0) / steps)
    finally:
        numba.set_num_threads(before)


def _launch(a: StepArrays, ker, args, n: int) -> None:
    """Call the step's parallel kernel (``n`` substeps) on the tuned thread count."""
    tuner = a.work.get("tuner")
    if tuner is None:
        tuner = a.work["tuner"] = ThreadTuner(numba.get_num_threads())
    run_tuned(tuner, True, ker, args, CHUNK, steps=n)


def _fused(scheme: str, a: StepArrays, s: State, o: State, h: float, n: int) -> bool:
    a.c[kn.C_H] = h
    ker = kn.explicit_step_kernel(scheme, a.effects, a.model.dtype.name, a.parallel)
    m = a.model
    if a.terms or a.obstacles is not None:
        # the terms' forces change within the frame, obstacles act after every substep:
        # one launch a substep
        for i in range(n):
            src, dst = (s, o) if i % 2 == 0 else (o, s)
            f = with_terms(a, src.x, src.v, src.f_ext, h)
            args = (src.x, src.v, src.x_prev, *m.topology, m.frozen, f, a.c, a.scratch, dst.x,
                    dst.v, dst.x_prev, 1)  # fmt: skip
            _launch(a, ker, args, 1) if a.parallel else ker(*args)
            project_obstacles(a, dst, h, scheme == "verlet")
        return n % 2 == 1
    args = (s.x, s.v, s.x_prev, *m.topology, m.frozen, s.f_ext, a.c, a.scratch, o.x, o.v,
            o.x_prev, n)  # fmt: skip
    if a.parallel:
        _launch(a, ker, args, n)
    else:
        ker(*args)
    return n % 2 == 1


def step_semi_implicit_euler(a: StepArrays, s: State, o: State, h: float, n: int = 1) -> bool:
    return _fused("euler", a, s, o, h, n)


def step_verlet(a: StepArrays, s: State, o: State, h: float, n: int = 1) -> bool:
    return _fused("verlet", a, s, o, h, n)


def _accel(a: StepArrays, x, v, f_ext, out) -> None:
    m = a.model
    if a.terms:
        f_ext = with_terms(a, x, v, f_ext, float(a.c[kn.C_H]))
    ker = kn.acceleration_kernel(a.effects, m.dtype.name, a.parallel)
    if a.parallel:
        with numba.parallel_chunksize(CHUNK):
            ker(x, v, *m.topology, m.frozen, f_ext, a.c, a.scratch, out)
    else:
        ker(x, v, *m.topology, m.frozen, f_ext, a.c, a.scratch, out)


def _post(a: StepArrays, o: State) -> None:
    if a.effects.clamp:
        kn.clamp_speed(o.v, a.model.frozen, o.v.dtype.type(a.vmax))
    if a.floor is not None:
        t = o.x.dtype.type
        kn.project_floor(o.x, o.v, a.model.frozen, t(a.floor[0]), t(a.floor[1]), t(a.floor[2]))
    project_obstacles(a, o, float(a.c[kn.C_H]), False)
    np.copyto(o.x_prev, o.x)


def _repeat(one):
    """``n`` substeps of a one-step integrator, ping-ponging the buffers."""

    def step(a: StepArrays, s: State, o: State, h: float, n: int = 1) -> bool:
        a.c[kn.C_H] = h  # the force terms' and obstacles' substep (no kernel here reads it)
        for i in range(n):
            if i % 2 == 0:
                one(a, s, o, h)
            else:
                one(a, o, s, h)
        return n % 2 == 1

    step.__doc__ = one.__doc__
    step.__name__ = one.__name__
    return step


def _rk4_stage(x, v, vk, ak, c, xt, vt) -> None:
    """One RK4 stage state, in place: ``xt = x + c vk``, ``vt = v + c ak``."""
    np.multiply(vk, c, out=xt)
    xt += x
    np.multiply(ak, c, out=vt)
    vt += v


def _rk4_one(a: StepArrays, s: State, o: State, h: float) -> None:
    """Classical RK4 on (x, v); floor contact inside every stage (:func:`kernels.floor_stage`).

    The particles on the floor at the step's start are the contact set: in each stage their
    position derivative loses its normal component while they press into the floor, and the floor
    supplies the normal (and Coulomb friction) acceleration, so a resting body has an exact fixed
    point at zero velocity. A projection after the step still catches particles that land in it.
    """
    w = a.work
    if "k" not in w or w["k"][0].shape != s.x.shape or w["k"][0].dtype != s.x.dtype:
        w["k"] = [np.empty_like(s.x) for _ in range(10)]
        w["k_contact"] = np.zeros(s.x.shape[1], np.bool_)
    a1, a2, a3, a4, xt, vt, d1, d2, d3, d4 = w["k"]
    x, v = s.x, s.v
    fl = a.floor
    if fl is not None:
        t = x.dtype.type
        contact, mu = w["k_contact"], t(fl[1])
        kn.floor_contacts(x, a.model.frozen, t(fl[0]), contact)

        def derivative(vk, ak, dk):
            kn.floor_stage(vk, ak, dk, contact, mu, t(h))
            return dk
    else:

        def derivative(vk, ak, dk):
            np.copyto(dk, vk)
            return dk

    _accel(a, x, v, s.f_ext, a1)
    v1 = derivative(v, a1, d1) if fl is not None else v
    half = h / 2
    _rk4_stage(x, v, v1, a1, half, xt, vt)
    _accel(a, xt, vt, s.f_ext, a2)
    v2 = derivative(vt, a2, d2)
    _rk4_stage(x, v, v2, a2, half, xt, vt)
    _accel(a, xt, vt, s.f_ext, a3)
    v3 = derivative(vt, a3, d3)
    _rk4_stage(x, v, v3, a3, h, xt, vt)
    _accel(a, xt, vt, s.f_ext, a4)
    v4 = derivative(vt, a4, d4) if fl is not None else vt
    # x+ = x + h/6 (v1 + 2 v2 + 2 v3 + v4), v+ = v + h/6 (a1 + 2 a2 + 2 a3 + a4)
    sixth = h / 6
    o.x[...] = x + sixth * (v1 + 2 * v2 + 2 * v3 + v4)
    o.v[...] = v + sixth * (a1 + 2 * a2 + 2 * a3 + a4)
    fr = a.model.frozen.astype(bool)
    if fr.any():
        o.x[:, fr] = x[:, fr]
        o.v[:, fr] = 0
    _post(a, o)


def _implicit_one(a: StepArrays, s: State, o: State, h: float) -> None:
    """Backward Euler, one Newton step by filtered PCG."""
    m = a.model
    w = a.work
    P = s.x.shape[1]
    K = m.slot_neighbour.shape[0]
    if "be" not in w or w["be"][0].shape[1] != P or w["be_k"] != K:
        w["be"] = [np.zeros((3, P)) for _ in range(10)]
        w["be_acc"] = np.empty_like(s.x)
        w["be_k"] = K
    x64, v64, f64, dv, D, R, Z, Pd, AP, free = w["be"]
    acc = w["be_acc"]
    if acc.dtype != s.x.dtype:
        acc = w["be_acc"] = np.empty_like(s.x)
    np.copyto(x64, s.x)
    np.copyto(v64, s.v)
    # forces at (x, v) [N]: the acceleration kernel times m (gravity enters as m g)
    _accel(a, s.x, s.v, s.f_ext, acc)
    mass = 1.0 / float(a.c[kn.C_INV_M])
    np.multiply(acc, mass, out=f64)
    fl = a.floor
    mu = float(fl[1]) if fl else 0.0
    vn = w.get("be_vn")
    if vn is None or vn.shape[0] != P:
        vn = w["be_vn"] = np.zeros(P)
    kn.be_constraints(
        x64, v64, acc, m.frozen, float(h), fl is not None, fl[0] if fl else 0.0, free, dv, vn
    )
    drag = float(a.c[kn.C_DRAG]) if a.effects.drag else 0.0
    b = float(a.c[kn.C_B]) if a.effects.damping else 0.0
    # warm start: the previous step's velocity change on free entries (exact in free fall,
    # close for smooth motion); constrained entries keep their prescribed values
    prev = w.get("be_prev")
    if prev is None or prev.shape != dv.shape:
        prev = w["be_prev"] = np.zeros_like(dv)
        prev[...] = np.asarray(a.c[kn.C_GX : kn.C_GZ + 1], np.float64)[:, None] * h
        if not a.effects.gravity:
            prev.fill(0.0)
    dv += free * prev
    solve = _be_solve_fn(a)
    args = (x64, v64, f64, free, mass, float(h), b, drag, dv, D, R, Z, Pd, AP)
    a.last_iterations = solve(*args)
    if fl is not None:
        # particles the step would carry through the floor become constraints that land them
        # exactly on it (v+_y = (floor - y) / h), and the system is solved again (warm start):
        # the springs respond implicitly instead of a projection injecting energy afterwards
        for _ in range(3):
            if kn.be_new_contacts(x64, v64, dv, free, float(h), float(fl[0]), vn) == 0:
                break
            a.last_iterations += solve(*args)
    fr = w.get("be_fr")
    if fr is None or fr.shape != (3, P):
        fr = w["be_fr"] = np.zeros((3, P))
    fr.fill(0.0)
    if fl is not None and mu > 0:
        # Coulomb: kinetic friction against the frictionless motion, re-solved implicitly;
        # contacts the friction would reverse stick instead (and are solved once more)
        if kn.be_friction_forces(v64, dv, free, vn, mu, mass, float(h), f64, fr):
            a.last_iterations += solve(*args)
            if kn.be_stick_reversed(v64, dv, free, f64, fr):
                a.last_iterations += solve(*args)
    np.copyto(prev, dv)
    v64 += dv
    _newton(a, s, x64, v64, free, mass, float(h), b, drag, solve)
    _conserve_momentum(a, s, x64, v64, free, mass, float(h))
    o.v[...] = v64
    o.x[...] = x64 + h * v64
    _post(a, o)


def _conserve_momentum(a: StepArrays, s: State, x64, v64, free, mass: float, h: float) -> None:
    """A body touching nothing (no pin, no contact: every live entry free): replace the step by
    its rigid motion closest to the inertial target ``y = x + h v + h^2 F_ext / m``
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


NEWTON_MAX = 4  # extra Newton iterations of the implicit step (only when the first is poor)
NEWTON_TOL = 1e-2  # velocity residual, relative to the step's velocity change
NEWTON_STRAIN = 0.05  # iterate only when some spring's length changes more than this per step


# threads from which the slot-table parallel PCG beats the serial per-spring one: it re-evaluates
# every spring's axis from both ends in each product, 4.3x the per-spring kernel's work (16^3
# stiff block, one thread: 2.75 vs 0.63 ms per iteration), and on a shared 2-core machine its
# five barriers per iteration each wait for a descheduled thread (16^3: 289 iterations took
# 3-24 s per frame). This was the 16^3 anomaly: 733 ms per frame there, against 274 ms at 20^3.
IMPLICIT_PARALLEL_THREADS = 8


def _be_solve_fn(a: StepArrays):
    """``solve(X, V, F, free, mass, h, b, drag, DV, D, R, Z, Pd, AP) -> iterations``: the
    parallel slot-table PCG for big bodies on many threads, else the serial per-spring one."""
    m = a.model
    k = float(a.c[kn.C_K])
    rtol = float(a.implicit_rtol)
    max_iter = int(a.implicit_max_iterations)
    if a.parallel and numba.get_num_threads() >= IMPLICIT_PARALLEL_THREADS:
        par = kn.be_solver(True)
        topo = (m.slot_neighbour, m.slot_rest.astype(np.float64),
                m.slot_rest_table.astype(np.float64), m.slot_stiffness_table.astype(np.float64),
                not m.uniform)  # fmt: skip

        def solve(X, V, F, free, mass, h, b, drag, DV, D, R, Z, Pd, AP):
            with numba.parallel_chunksize(CHUNK):
                return par(X, V, F, *topo, free, k, b, mass, h, drag, rtol, max_iter,
                           DV, D, R, Z, Pd, AP)  # fmt: skip

        return solve
    S = m.spring_count
    w = a.work
    if "sp" not in w or w["sp"][0].shape[0] != S:
        w["sp"] = (np.zeros((S, 3)), np.zeros(S), np.zeros(S))
    U, CA, CI = w["sp"]

    def solve(X, V, F, free, mass, h, b, drag, DV, D, R, Z, Pd, AP):
        return kn.be_solve_springs(X, V, F, m.springs, m.rest_length, m.stiffness_scale, free,
                                   k, b, mass, h, drag, rtol, max_iter, DV, D, R, Z, Pd, AP,
                                   U, CA, CI)  # fmt: skip

    return solve


def _newton(a, s, x0, v, free, mass, h, b, drag, solve) -> None:
    """Further Newton iterations on ``g(v) = M (v - v0) - h f(x0 + h v, v) = 0`` while the
    velocity residual ``h |g| / (h m)`` exceeds ``NEWTON_TOL`` of the velocity change: the first
    (Baraff-Witkin) step linearises at x0, which under a huge force (1000 N on one 10 g
    particle) overshoots and creates energy. Steps whose springs change length by less than
    ``NEWTON_STRAIN`` of the rest length (almost all) skip this entirely."""
    m = a.model
    w = a.work
    P = x0.shape[1]
    if "nt" not in w or w["nt"][0].shape != (3, P) or w["nt"][0].dtype != s.x.dtype:
        w["nt"] = [np.empty((3, P), s.x.dtype) for _ in range(3)]
        w["nt64"] = [np.zeros((3, P)) for _ in range(8)]
    xt, vt, acc = w["nt"]
    xk, fres, delta, D, R, Z, Pd, AP = w["nt64"]
    v0 = s.v.astype(np.float64)
    zeros = w.setdefault("nt_zero", np.zeros((3, P)))
    if zeros.shape != (3, P):
        zeros = w["nt_zero"] = np.zeros((3, P))
    sp = m.springs
    if sp.shape[0] == 0:
        return
    # the linearisation is only poor when springs change length a lot within the step
    dvs = v[:, sp[:, 1]] - v[:, sp[:, 0]]
    if h * float(np.sqrt((dvs * dvs).sum(axis=0)).max() / m.rest_length.min()) < NEWTON_STRAIN:
        return
    for _ in range(NEWTON_MAX):
        np.multiply(v, h, out=xk)
        xk += x0
        xt[...] = xk
        vt[...] = v
        _accel(a, xt, vt, s.f_ext, acc)
        # F' = f(x_k, v_k) - M (v_k - v0) / h on free entries: then A delta = h F'
        np.multiply(acc, mass, out=fres)
        fres += w["be_fr"]  # the floor's friction force stays part of the step
        fres -= (mass / h) * (v - v0)
        fres *= free
        change = float(np.abs(v - v0).max()) + 1e-12
        if h * float(np.abs(fres).max()) / mass <= NEWTON_TOL * change:
            return
        delta.fill(0.0)
        a.last_iterations += solve(xk, zeros, fres, free, mass, h, b, drag, delta, D, R, Z, Pd, AP)
        v += delta


def _vbd_one(a: StepArrays, s: State, o: State, h: float) -> None:
    """Backward Euler by Vertex Block Descent (the solver object lives with the arrays)."""
    from softbody_server.physics.solvers.vbd import VBDSolver

    solver = a.work.get("vbd")
    if solver is None:
        solver = a.work["vbd"] = VBDSolver(a.model)
    elif solver.model is not a.model:
        solver.update(a.model)
    c = a.c
    e = a.effects
    if a.terms:  # the force terms (volume, contacts) at the step's start, as external forces
        s = copy.copy(s)
        s.f_ext = with_terms(a, s.x, s.v, s.f_ext, h)
    solver.step(
        s, o, h,
        k=float(c[kn.C_K]),
        b=float(c[kn.C_B]) if e.damping else 0.0,
        mass=1.0 / float(c[kn.C_INV_M]),
        gravity=np.asarray(c[kn.C_GX : kn.C_GZ + 1], np.float64) if e.gravity else np.zeros(3),
        global_force=(
            np.asarray(c[kn.C_FX : kn.C_FZ + 1], np.float64) if e.global_force else np.zeros(3)
        ),
        drag=float(c[kn.C_DRAG]) if e.drag else 0.0,
        vmax=float(a.vmax) if e.clamp else 0.0,
        floor=(a.floor[0], a.floor[1]) if a.floor is not None else None,
    )  # fmt: skip
    a.last_iterations = solver.iterations
    project_obstacles(a, o, h, False)


step_rk4 = _repeat(_rk4_one)
step_implicit_euler = _repeat(_implicit_one)

STEPPERS = {
    "semi-implicit-euler": step_semi_implicit_euler,
    "verlet": step_verlet,
    "rk4": step_rk4,
    "implicit-euler": step_implicit_euler,
    "vbd": _repeat(_vbd_one),
}
