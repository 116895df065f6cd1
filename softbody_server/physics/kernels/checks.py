"""Cheap serial passes over a state: the watchdog's check, the largest speed, spring lengths."""

from __future__ import annotations

import numba
import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def check_state(X, V, limit):
    """0 when every entry of ``X, V (3, P)`` is finite and ``|x| <= limit`` [m]; 1 for a
    non-finite value, 2 for a diverged coordinate. Serial on purpose: one cheap pass per frame
    that must not wake a second thread (tail latency on a shared machine)."""
    P = X.shape[1]
    worst = 0.0
    for p in range(P):
        s = X[0, p] + X[1, p] + X[2, p] + V[0, p] + V[1, p] + V[2, p]
        if not np.isfinite(s):
            return 1
        for a in range(3):
            worst = max(worst, abs(X[a, p]))
    return 2 if worst > limit else 0


@njit(cache=True, nogil=True)
def max_speed_kernel(V):
    """The largest particle speed [m/s]."""
    P = V.shape[1]
    m = 0.0
    for p in range(P):
        s = V[0, p] ** 2 + V[1, p] ** 2 + V[2, p] ** 2
        m = max(m, s)
    return np.sqrt(m)


@njit(cache=True, nogil=True, inline="always")
def spring_length(X, i, j):
    """``|x_j - x_i|`` [m] at ``X (3, P)``: the differences in ``X``'s precision, their squares
    summed x, y, z in float64. Every pass that reports or measures a spring's length uses it, so
    they all give the same floats."""
    d2 = 0.0
    for a in range(3):
        d = X[a, j] - X[a, i]
        d2 += d * d
    return np.sqrt(d2)


@njit(cache=True, nogil=True)
def spring_lengths(X, springs, out):
    """Current length [m] of every spring ``springs (S, 2)`` into ``out (S,)``."""
    for s in range(springs.shape[0]):
        out[s] = spring_length(X, springs[s, 0], springs[s, 1])


def numba_threads() -> int:
    """How many threads the parallel kernels use."""
    return numba.get_num_threads()
