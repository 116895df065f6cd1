"""The changing state: positions, velocities, previous positions and external forces."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class State:
    """Kernel-side state arrays, struct of arrays ``(3, P)`` in the model's dtype.

    ``x`` positions [m], ``v`` velocities [m/s], ``x_prev`` previous positions [m] (Verlet),
    ``f_ext`` per-particle external force [N]. The ``(P, 3)`` views named in the architecture
    (:attr:`positions`, :attr:`velocities`, :attr:`previous_positions`, :attr:`external_force`)
    are transposed views of the same memory (no copy).
    """

    x: np.ndarray
    v: np.ndarray
    x_prev: np.ndarray
    f_ext: np.ndarray

    @classmethod
    def at_rest(cls, rest_positions: np.ndarray, dtype) -> State:
        x = np.ascontiguousarray(np.asarray(rest_positions).T, dtype=dtype)
        return cls(x=x, v=np.zeros_like(x), x_prev=x.copy(), f_ext=np.zeros_like(x))

    @classmethod
    def like(cls, other: State) -> State:
        return cls(
            x=np.empty_like(other.x),
            v=np.empty_like(other.v),
            x_prev=np.empty_like(other.x_prev),
            f_ext=other.f_ext,  # shared: external forces are an input, not a result
        )

    def copy_from(self, other: State) -> None:
        np.copyto(self.x, other.x)
        np.copyto(self.v, other.v)
        np.copyto(self.x_prev, other.x_prev)

    def copy(self) -> State:
        return State(self.x.copy(), self.v.copy(), self.x_prev.copy(), self.f_ext.copy())

    @property
    def particle_count(self) -> int:
        return int(self.x.shape[1])

    @property
    def positions(self) -> np.ndarray:
        """``(P, 3)`` [m] view."""
        return self.x.T

    @property
    def velocities(self) -> np.ndarray:
        """``(P, 3)`` [m/s] view."""
        return self.v.T

    @property
    def previous_positions(self) -> np.ndarray:
        """``(P, 3)`` [m] view."""
        return self.x_prev.T

    @property
    def external_force(self) -> np.ndarray:
        """``(P, 3)`` [N] view."""
        return self.f_ext.T
