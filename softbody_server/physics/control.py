"""Control: the external forces on the bodies (the viewers' push, a global force, scripts).

- local force: one force [N] on each of a set of particles (a viewer's push or pull);
- global force: one force [N] on every particle (wind; a kernel coefficient, not a table);
- scripted forces: ``(force [N], start [s], stop [s], mask (P,) bool)``, on during
  ``start <= t < stop`` (a scene's ``[[effects.forces]]``), switched at frame starts.

:meth:`Control.external_force` is the per-particle table the kernels read (``f_ext``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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

    def set_local(self, indices, force) -> None:
        self.local_idx = np.unique(self.indices(indices, "local force"))
        self.local_force = np.asarray(params.vector3(force, "local force"), np.float64)
        if not np.any(self.local_force):
            self.local_idx = np.zeros(0, np.int64)

    def clear_local(self) -> None:
        self.local_idx = np.zeros(0, np.int64)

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
        if self.local_idx.size:
            f[:, self.local_idx] += self.local_force[:, None]
        for i in self.scripted_on:
            sf, mask = self.scripted[i]
            f[:, mask] += np.asarray(sf.force)[:, None]
        return f
