"""Control: the external forces on the bodies (the viewers' push, a global force, scripts).

- local force: one force [N] on each of a set of particles (a script's push, a viewer's grab),
  or *balanced* (a viewer's click, :meth:`Control.balanced_table`): the same force with its
  rigid-body part taken out over the body around it, re-made every frame, so it dents the body
  without moving it as a whole;
- global force: one force [N] on every particle (wind; a kernel coefficient, not a table);
- scripted forces: ``(force [N], start [s], stop [s], mask (P,) bool)``, on during
  ``start <= t < stop`` (a scene's ``[[effects.forces]]``), switched at frame starts.

:meth:`Control.external_force` is the per-particle table the kernels read (``f_ext``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from softbody_server import params
from softbody_server.errors import UserError


@dataclass
class ScriptedForce:
    force: tuple[float, float, float]  # [N] per selected particle
    start: float  # [s]
    stop: float  # [s]


class Control:
    def __init__(self, particle_count: int, *, global_force=(0.0, 0.0, 0.0), scripted=()):
        self.particle_count = int(particle_count)
        self.global_force = np.asarray(global_force, np.float64)
        self.scripted: list[tuple] = list(scripted)  # [(ScriptedForce-like, mask (P,) bool)]
        self.scripted_on: tuple = ()
        self.local_idx = np.zeros(0, np.int64)
        self.local_force = np.zeros(3)
        self.balanced_on = None  # the simulator, while a balanced push is on
        self._supports: tuple = (None, [])  # ((model, indices), the pushes' supports)

    def indices(self, indices, what: str) -> np.ndarray:
        """Particle indices ``(n,) int64``, checked against the particle count."""
        try:
            idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        except (TypeError, ValueError, OverflowError):
            raise UserError(f"{what}: particle indices must be integers") from None
        P = self.particle_count
        if idx.size and (idx.min() < 0 or idx.max() >= P):
            raise UserError(f"{what}: particle index out of range 0..{P - 1}")
        return idx

    def set_local(self, indices, force, *, balanced_on=None) -> None:
        """``force`` [N] on each of ``indices``. ``balanced_on``: the simulator (its ``model``
        and ``positions``) for a balanced push instead (:meth:`balanced_table`)."""
        self.local_idx = np.unique(self.indices(indices, "local force"))
        self.local_force = np.asarray(params.vector3(force, "local force"), np.float64)
        self.balanced_on = None
        if not np.any(self.local_force):
            self.local_idx = np.zeros(0, np.int64)
        elif self.local_idx.size:
            self.balanced_on = balanced_on

    @property
    def balanced(self) -> bool:
        """A balanced push is on: its table follows the positions (re-made every frame)."""
        return self.balanced_on is not None

    def balanced_table(self, model, positions) -> np.ndarray:
        """``(3, P)`` [N]: the local force, balanced (:func:`balanced_push`) over its support
        (:func:`push_support`) in each spring-connected body it touches, at ``positions (P,
        3)`` [m]; a body with a pinned particle is anchored and gets the plain force."""
        key = self._supports[0]
        if key is None or key[0] is not model or key[1] != self.local_idx.tobytes():
            labels = body_labels(model)
            supports = []
            for label in np.unique(labels[self.local_idx]):
                body = labels == label
                if not np.any(body & model.pinned):
                    supports.append(push_support(model, self.local_idx, body))
            self._supports = ((model, self.local_idx.tobytes()), supports)
        x = np.asarray(positions, np.float64)
        f = np.zeros((self.particle_count, 3))
        f[self.local_idx] = self.local_force
        for support in self._supports[1]:
            f[support] = balanced_push(f[support], x[support])
        return np.ascontiguousarray(f.T)

    def clear_local(self) -> None:
        self.local_idx = np.zeros(0, np.int64)
        self.balanced_on = None

    def set_global(self, force) -> None:
        self.global_force = np.asarray(params.vector3(force, "global force"), np.float64)

    def update(self, time: float) -> bool:
        """Switch scripted forces for simulated ``time`` [s]; True when the set changed."""
        on = tuple(i for i, (f, _) in enumerate(self.scripted) if f.start <= time < f.stop)
        if on == self.scripted_on:
            return False
        self.scripted_on = on
        return True

    def reset(self) -> None:
        """Back to the start: no local force, no scripted force on (the global force stays)."""
        self.clear_local()
        self.scripted_on = ()

    @property
    def local_active(self) -> bool:
        return bool(self.local_idx.size or self.scripted_on)

    @property
    def global_active(self) -> bool:
        return bool(np.any(self.global_force != 0))

    def external_force(self) -> np.ndarray:
        """``(3, P) float64`` [N]: the local and the scripted forces that are on."""
        f = np.zeros((3, self.particle_count))
        if self.balanced_on is not None:
            sim = self.balanced_on
            f += self.balanced_table(sim.model, sim.positions)
        elif self.local_idx.size:
            f[:, self.local_idx] += self.local_force[:, None]
        for i in self.scripted_on:
            sf, mask = self.scripted[i]
            f[:, mask] += np.asarray(sf.force)[:, None]
        return f


def body_labels(model) -> np.ndarray:
    """``(P,) int``: which spring-connected body each particle belongs to (a cut-off piece is a
    body of its own; a dead particle is alone)."""
    P = model.particle_count
    i, j = model.springs[:, 0], model.springs[:, 1]
    graph = coo_matrix((np.ones(len(i), np.int8), (i, j)), shape=(P, P))
    return connected_components(graph, directed=False)[1]


SUPPORT = 3.0
"""A balanced push's support: the particles of its body within this many patch radii of the
pushed patch (at rest), or the whole body when it is smaller."""


def push_support(model, indices: np.ndarray, body: np.ndarray) -> np.ndarray:
    """The particles (indices) of ``body (P,) bool`` that carry a balanced push on ``indices``:
    those within :data:`SUPPORT` patch radii of the pushed patch's centre, in the rest shape
    (the patch radius: its farthest particle from that centre, at least one cell)."""
    rest = np.asarray(model.rest_positions, np.float64)
    patch = rest[indices[body[indices]]]
    centre = patch.mean(axis=0)
    radius = max(float(np.sqrt(((patch - centre) ** 2).sum(axis=1).max())), model.cell_size)
    if not radius > 0:
        return np.flatnonzero(body)
    near = ((rest - centre) ** 2).sum(axis=1) <= (SUPPORT * radius) ** 2
    return np.flatnonzero(body & near)


def balanced_push(force: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """``force (n, 3)`` [N] on ``n`` equal-mass particles at ``positions (n, 3)`` [m], less its
    rigid-body part: ``f_j - m (a + alpha x r_j)``, where ``a`` and ``alpha`` are the linear
    and angular acceleration the force would give the particles as one rigid whole (``r_j``
    from their centre of mass). The result has zero net force and zero torque (about any
    point), so momentum and angular momentum stay as they are: the force deforms, it does not
    move. (d'Alembert: the push plus the opposite of its rigid motion's inertial force, spread
    by mass.)"""
    f = np.asarray(force, np.float64)
    r = np.asarray(positions, np.float64)
    r = r - r.mean(axis=0)
    torque = np.cross(r, f).sum(axis=0)
    inertia = np.eye(3) * np.einsum("ij,ij->", r, r) - r.T @ r  # per unit particle mass
    alpha = np.linalg.lstsq(inertia, torque, rcond=None)[0]  # a line of particles: its axis
    return f - f.mean(axis=0) - np.cross(alpha, r)
