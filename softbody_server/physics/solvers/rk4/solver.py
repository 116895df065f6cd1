"""``rk4``: classical Runge-Kutta on (x, v), the accuracy reference.

Floor contact inside every stage (a unilateral constraint with Coulomb friction,
:func:`~softbody_server.physics.kernels.contact.floor_stage`), the clamp as a projection after
the step. Four acceleration launches and a few numpy operations per step.
"""

from __future__ import annotations

import numpy as np

from softbody_server.physics.kernels import contact
from softbody_server.physics.solvers.base import Solver, StepArrays, acceleration, post
from softbody_server.physics.state import State


def _stage(x, v, vk, ak, c, xt, vt) -> None:
    """One RK4 stage state, in place: ``xt = x + c vk``, ``vt = v + c ak``."""
    np.multiply(vk, c, out=xt)
    xt += x
    np.multiply(ak, c, out=vt)
    vt += v


class RK4(Solver):
    """Classical RK4; scratch: ten ``(3, P)`` stage arrays and the contact set."""

    name = "rk4"

    def __init__(self, model):
        super().__init__(model)
        self.k: list[np.ndarray] | None = None  # a1..a4, xt, vt, d1..d4 (state dtype)
        self.contact: np.ndarray | None = None  # (P,) bool: on the floor at the step's start

    def _scratch(self, x: np.ndarray) -> list[np.ndarray]:
        if self.k is None or self.k[0].shape != x.shape or self.k[0].dtype != x.dtype:
            self.k = [np.empty_like(x) for _ in range(10)]
            self.contact = np.zeros(x.shape[1], np.bool_)
        return self.k

    def one(self, s: State, o: State, a: StepArrays, h: float) -> None:
        """One step. The particles on the floor at the step's start are the contact set: in
        each stage their position derivative loses its normal component while they press into
        the floor, and the floor supplies the normal (and Coulomb friction) acceleration, so a
        resting body has an exact fixed point at zero velocity. A projection after the step
        still catches particles that land in it."""
        a1, a2, a3, a4, xt, vt, d1, d2, d3, d4 = self._scratch(s.x)
        x, v = s.x, s.v
        fl = a.floor
        if fl is not None:
            t = x.dtype.type
            cset, mu = self.contact, t(fl[1])
            contact.floor_contacts(x, a.model.frozen, t(fl[0]), cset)

            def derivative(vk, ak, dk):
                contact.floor_stage(vk, ak, dk, cset, mu, t(h))
                return dk
        else:

            def derivative(vk, ak, dk):
                np.copyto(dk, vk)
                return dk

        acceleration(a, x, v, s.f_ext, a1)
        v1 = derivative(v, a1, d1) if fl is not None else v
        half = h / 2
        _stage(x, v, v1, a1, half, xt, vt)
        acceleration(a, xt, vt, s.f_ext, a2)
        v2 = derivative(vt, a2, d2)
        _stage(x, v, v2, a2, half, xt, vt)
        acceleration(a, xt, vt, s.f_ext, a3)
        v3 = derivative(vt, a3, d3)
        _stage(x, v, v3, a3, h, xt, vt)
        acceleration(a, xt, vt, s.f_ext, a4)
        v4 = derivative(vt, a4, d4) if fl is not None else vt
        # x+ = x + h/6 (v1 + 2 v2 + 2 v3 + v4), v+ = v + h/6 (a1 + 2 a2 + 2 a3 + a4)
        sixth = h / 6
        o.x[...] = x + sixth * (v1 + 2 * v2 + 2 * v3 + v4)
        o.v[...] = v + sixth * (a1 + 2 * a2 + 2 * a3 + a4)
        fr = a.model.frozen.astype(bool)
        if fr.any():
            o.x[:, fr] = x[:, fr]
            o.v[:, fr] = 0
        post(a, o)
