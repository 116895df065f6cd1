"""The changing state: positions, velocities, previous positions and external forces."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ALIGN = 64  # bytes: a cache line, and a whole AVX-512 vector


def aligned_empty(shape, dtype) -> np.ndarray:
    """An uninitialised C-contiguous array whose data starts on a 64-byte boundary (numpy only
    promises 16: vector loads that straddle cache lines measurably slow the step)."""
    dtype = np.dtype(dtype)
    n = int(np.prod(shape)) * dtype.itemsize
    raw = np.empty(n + ALIGN, dtype=np.uint8)
    start = (-raw.ctypes.data) % ALIGN
    return raw[start : start + n].view(dtype).reshape(shape)


def aligned_like(a: np.ndarray) -> np.ndarray:
    return aligned_empty(a.shape, a.dtype)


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
        x = aligned_empty((3, len(rest_positions)), dtype)
        x[...] = np.asarray(rest_positions).T
        v = aligned_like(x)
        v.fill(0)
        x_prev = aligned_like(x)
        x_prev[...] = x
        f_ext = aligned_like(x)
        f_ext.fill(0)
        return cls(x=x, v=v, x_prev=x_prev, f_ext=f_ext)

    @classmethod
    def like(cls, other: State) -> State:
        return cls(
            x=aligned_like(other.x),
            v=aligned_like(other.v),
            x_prev=aligned_like(other.x_prev),
            f_ext=other.f_ext,  # shared: external forces are an input, not a result
        )

    def copy_from(self, other: State) -> None:
        np.copyto(self.x, other.x)
        np.copyto(self.v, other.v)
        np.copyto(self.x_prev, other.x_prev)

    def copy(self) -> State:
        out = State.like(self)
        out.copy_from(self)
        out.f_ext = aligned_like(self.f_ext)
        out.f_ext[...] = self.f_ext
        return out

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
