"""Momentum of an unconverged implicit step: the rigid fit shared by the backward-Euler solvers.

A backward-Euler step from ``(x, v)`` to ``x+ = x + h v+`` is the minimiser of the incremental
potential ``G(x+) = sum m/(2h^2) |x+ - y|^2 + E(x+)`` (``y = x + h v + h^2 F_ext/m``, E the
internal energy of springs and damping).
"""

from __future__ import annotations

import numpy as np


def rigid_fit(x: np.ndarray, y: np.ndarray, sel: np.ndarray) -> None:
    """Replace ``x[:, sel]`` by the rigid motion of itself closest to ``y[:, sel]`` (equal
    masses; Kabsch), in place.

    At the minimum of G every rigid motion is stationary; as internal (spring, damping) energy
    is invariant under rigid motions, this is ``sum m (x - y) = 0`` and
    ``sum m x × (x - y) = 0``: the internal forces' net force and torque vanish. An unconverged
    iterate does not satisfy them; the fit does, and lowers G (only the inertia term changes,
    to its minimum over rigid motions). Linear momentum is then conserved to round-off and the
    angular momentum changes only by backward Euler's own ``h sum m v+ × v``.
    """
    xs = x[:, sel]
    ys = y[:, sel]
    cx = xs.mean(axis=1, keepdims=True)
    cy = ys.mean(axis=1, keepdims=True)
    a = xs - cx
    b = ys - cy
    u, _, vt = np.linalg.svd(a @ b.T)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    rot = (u @ np.diag([1.0, 1.0, d]) @ vt).T  # rot @ a ≈ b
    x[:, sel] = rot @ a + cy
