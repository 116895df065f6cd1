"""The merit of the implicit-euler step's Newton iterations: the step's incremental potential.

Backward Euler's velocity equation ``g(v) = M (v - v0) - h f(x0 + h v, v) = 0`` is, for forces
``f = -grad E(x) - B v - c v + f_lin`` (springs and volume cells ``E``, the springs' axial
damping ``B``, drag ``c``, constant forces ``f_lin``: gravity, the global and local forces, the
floor's friction of this step), the stationarity condition of

    Phi(v) = m/2 |v - v0|^2 + E(x0 + h v) + h/2 v^T B v + h c/2 |v|^2 - h f_lin . v,

with ``B`` frozen at the step's start (its axes at ``x0``): ``grad Phi = -h (f - M (v - v0) /
h)``, the residual the iterations solve for. Their matrix (the springs' clamped stiffness, the
volume cells' Gauss-Newton ``kappa V0 g g^T``) is positive definite, so each Newton step is a
descent direction of ``Phi``; :func:`line_search` halves it until ``Phi`` decreases enough
(Armijo). Without it a step far past the linear range (``omega h ~ 28``: the mirrored block
with ``kappa = 1e5`` and one 10 ms step) overshoots, the iterations do not converge, and where
they stop is decided by round-off (issue 12). Only steps that take the Newton iterations at all
(large strains) evaluate ``Phi``; a full step that decreases it is kept as it is.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from softbody_server.physics.kernels import springs as kn
from softbody_server.physics.kernels.checks import spring_length
from softbody_server.physics.volume import volume_energy

ARMIJO = 1e-4  # sufficient decrease: Phi(v + t d) <= Phi(v) + ARMIJO t grad Phi . d
HALVINGS = 12  # at most this many halvings of a step (then the smallest is taken)


@njit(cache=True, nogil=True, error_model="numpy")
def spring_energy(X, springs, rest, kscale, k):
    """``k/2 sum_s kscale_s (|x_j - x_i| - L_s)^2`` [J] (float64)."""
    e = 0.0
    for s in range(springs.shape[0]):
        d = spring_length(X, springs[s, 0], springs[s, 1]) - rest[s]
        e += kscale[s] * d * d
    return 0.5 * k * e


@njit(cache=True, nogil=True, error_model="numpy")
def damping_power(X, V, springs):
    """``1/2 sum_s (u_s . (v_j - v_i))^2`` with the axes ``u_s`` at ``X`` (float64; times ``b``
    it is ``v^T B v / 2``)."""
    e = 0.0
    for s in range(springs.shape[0]):
        i = springs[s, 0]
        j = springs[s, 1]
        a = 0.0
        w = 0.0
        for c in range(3):
            u = X[c, j] - X[c, i]
            a += u * u
            w += u * (V[c, j] - V[c, i])
        if a > 0.0:
            e += w * w / a
    return 0.5 * e


class Merit:
    """``Phi(v)`` of one step (see the module doc), up to a constant; ``None`` from :meth:`make`
    when a force term has no energy the step could be measured by (body-body contacts: their
    friction anchors are not conservative), and the iterations then run without a search."""

    def __init__(self, a, s, x0, v0, mass: float, h: float, b: float, drag: float, friction):
        m = a.model
        self.x0, self.v0, self.mass, self.h, self.b, self.drag = x0, v0, mass, h, b, drag
        self.args = (m.springs, m.rest_length.astype(np.float64),
                     m.stiffness_scale.astype(np.float64), float(a.c[kn.C_K]))  # fmt: skip
        c, e = a.c, a.effects
        acc = np.zeros(3)
        if e.gravity:
            acc += np.asarray(c[kn.C_GX : kn.C_GZ + 1], np.float64)
        flin = np.zeros_like(x0)
        flin += (mass * acc)[:, None]
        if e.global_force:
            flin += np.asarray(c[kn.C_FX : kn.C_FZ + 1], np.float64)[:, None]
        if e.local_force:
            flin += s.f_ext
        flin += friction
        flin[:, ~np.asarray(m.alive, bool)] = 0.0
        self.flin = flin
        self.x = np.empty_like(x0)
        vol = a.volume
        self.vol = None
        if vol is not None:
            f64 = (vol.Minv.astype(np.float64), vol.coef.astype(np.float64),
                   vol.signs.astype(np.float64), np.empty(vol.gradients.shape))  # fmt: skip
            self.vol = (vol.cells, vol.live, *f64)

    @classmethod
    def make(cls, a, *args):
        if any(t.kind != "volume" for t in a.terms):
            return None
        return cls(a, *args)

    def __call__(self, v) -> float:
        h = self.h
        np.multiply(v, h, out=self.x)
        self.x += self.x0
        d = v - self.v0
        phi = 0.5 * self.mass * float((d * d).sum())
        phi += spring_energy(self.x, *self.args)
        if self.vol is not None:
            phi += volume_energy(self.x, *self.vol)
        if self.b:
            phi += h * self.b * damping_power(self.x0, v, self.args[0])
        if self.drag:
            phi += 0.5 * h * self.drag * float((v * v).sum())
        return phi - h * float((self.flin * v).sum())


def line_search(merit: Merit, v, phi: float, step, slope: float, trial) -> tuple[float, float]:
    """``v += t step`` for the largest ``t = 2^-i`` with ``Phi(v + t step) <= phi + ARMIJO t
    slope`` (``slope = grad Phi . step < 0``), the smallest after ``HALVINGS``; returns ``(t,
    Phi(v))``. ``trial``: a scratch array like ``v``."""
    t = 1.0
    for _ in range(HALVINGS + 1):
        np.multiply(step, t, out=trial)
        trial += v
        pt = merit(trial)
        if pt <= phi + ARMIJO * t * slope:
            break
        t *= 0.5
    np.copyto(v, trial)
    return t, pt
