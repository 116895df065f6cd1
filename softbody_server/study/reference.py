"""A fast reference stepper: classic RK4 at a tiny step, the whole substep loop compiled.

The ``rk4`` solver (:class:`~softbody_server.physics.solvers.rk4.RK4`) launches four
acceleration kernels and a dozen numpy operations per step from Python (≈ 0.2 ms per step on a
100-particle body, almost all of it interpreter overhead). The study's references take hundreds
of thousands of steps, so this module runs the *same* method — the physics' own compiled
acceleration kernel, the same stage formulas, frozen particles held, the same floor contact
inside the stages and projection after each step — with the loop over substeps inside one
compiled function.
"""

from __future__ import annotations

import functools
import weakref

import numpy as np
from numba import njit

from softbody_server.physics.kernels import contact
from softbody_server.physics.kernels import springs as kn


@njit(inline="always")
def _stage(X, V, VK, AK, c, XT, VT, VS, keep):
    """One RK4 stage state: ``XT = X + c VK``, ``VT = V + c AK`` (and ``VS = VT`` when ``keep``).

    A module global (inlined), not a closure variable, so the loop's cache key is unchanged."""
    P = X.shape[1]
    for a in range(3):
        for p in range(P):
            XT[a, p] = X[a, p] + c * VK[a, p]
            VT[a, p] = V[a, p] + c * AK[a, p]
            if keep:
                VS[a, p] = VT[a, p]


@functools.cache
def _rk4_loop(effects: kn.Effects, dtype_name: str):
    """The compiled loop; ``args`` are the acceleration kernel's arguments between ``(X, V)``
    and its output ``A`` (the model's topology tables, frozen mask, forces, coefficients)."""
    acc = kn.acceleration_kernel(effects, dtype_name, False)
    project_floor = contact.project_floor
    floor_contacts = contact.floor_contacts
    floor_stage = contact.floor_stage

    @njit(cache=True, nogil=True)
    def loop(X, V, args, frozen, h, n, floor_on, floor_y, mu, restitution,
             A1, A2, A3, A4, XT, VT, V2, V3, D1, contact):  # fmt: skip
        P = X.shape[1]
        half = h / 2.0
        sixth = h / 6.0
        for _ in range(n):
            if floor_on:  # the floor inside every stage, as the rk4 solver
                floor_contacts(X, frozen, floor_y, contact)
            acc(X, V, *args, A1)
            if floor_on:
                floor_stage(V, A1, D1, contact, mu, h)
            else:
                D1[...] = V
            _stage(X, V, D1, A1, half, XT, VT, V2, True)
            acc(XT, VT, *args, A2)
            if floor_on:
                floor_stage(VT, A2, V2, contact, mu, h)
            _stage(X, V, V2, A2, half, XT, VT, V3, True)
            acc(XT, VT, *args, A3)
            if floor_on:
                floor_stage(VT, A3, V3, contact, mu, h)
            _stage(X, V, V3, A3, h, XT, VT, VT, False)
            acc(XT, VT, *args, A4)
            if floor_on:
                floor_stage(VT, A4, VT, contact, mu, h)
            for a in range(3):
                for p in range(P):
                    if frozen[p]:
                        V[a, p] = 0.0
                        continue
                    X[a, p] += sixth * (D1[a, p] + 2.0 * V2[a, p] + 2.0 * V3[a, p] + VT[a, p])
                    V[a, p] += sixth * (A1[a, p] + 2.0 * A2[a, p] + 2.0 * A3[a, p] + A4[a, p])
            if floor_on:
                project_floor(X, V, frozen, floor_y, mu, restitution)

    return loop


def _accel_args(a, s) -> tuple:
    """The acceleration kernel's arguments after ``(X, V)`` and before ``A``, exactly as
    ``physics.solvers.base.acceleration`` passes them (two generations of its signature)."""
    m = a.model
    if hasattr(m, "topology"):
        return (*m.topology, m.frozen, s.f_ext, a.c, a.scratch)
    return (m.slot_neighbour, m.slot_rest, m.slot_rest_table, m.slot_stiffness_table, m.frozen,
            s.f_ext, a.c)  # fmt: skip


_SCRATCH: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _scratch(sim, x: np.ndarray) -> list:
    """The loop's stage arrays for ``sim`` (nine like ``x`` and the contact set), made once."""
    work = _SCRATCH.get(sim)
    if work is None or work[0].shape != x.shape:
        work = _SCRATCH[sim] = [np.empty_like(x) for _ in range(9)] + [
            np.zeros(x.shape[1], np.bool_)
        ]
    return work


def rk4_frame(sim, substeps: int) -> None:
    """Advance ``sim`` by one frame ``sim.params.dt`` in ``substeps`` RK4 steps (compiled loop).

    Float64 simulators only. Scripted forces switch at the frame start, as in ``Simulator.step``.
    """
    a = sim._arrays
    m = a.model
    s = sim.state
    if s.x.dtype != np.float64:
        raise ValueError("rk4_frame: the reference runs in float64")
    if sim.control.update(sim.time):  # scripted forces switch on/off at frame boundaries
        sim._apply_forces()
    work = _scratch(sim, s.x)
    fl = a.floor
    loop = _rk4_loop(a.effects, m.dtype.name)
    h = sim.params.dt / substeps
    loop(s.x, s.v, _accel_args(a, s), m.frozen, h, int(substeps), fl is not None,
         fl[0] if fl else 0.0, fl[1] if fl else 0.0, fl[2] if fl else 0.0, *work)  # fmt: skip
    np.copyto(s.x_prev, s.x)
    sim.time += sim.params.dt
