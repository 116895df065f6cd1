"""What a simulator reports, in serial GIL-free passes (issue 15): the energy's terms and the
springs' and particles' stress.

:func:`energy_terms` writes the terms that :meth:`~softbody_server.physics.outputs.Outputs.energy`
sums, in the order and with the arithmetic its numpy expression used (``v`` and ``x`` widened to
float64, each spring's length as :func:`~.checks.spring_lengths` computes it, then
``scale * ext * ext``): summing them with numpy gives the same floats, bit for bit. What it saves
is numpy's temporaries (the alive and movable copies, the widened arrays, the lengths and
extensions): at bunny resolution 40 the energy went from about 2.0 to about 0.9 ms, of which the
volume term's energy is 0.36 ms.

:func:`spring_stress` and :func:`particle_stress` likewise do numpy's arithmetic of
:meth:`~softbody_server.physics.outputs.Outputs.particle_stress` (float64 strain rounded to
float32; a particle's springs summed in float32 in slot order, as numpy's reduction over the
first axis of the ``(K, P)`` table adds its rows, then divided in float64): the same floats.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from softbody_server.physics.kernels.checks import spring_length


@njit(cache=True, nogil=True)
def energy_terms(X, V, alive, pinned, gravity, springs, rest_length, scale, kin, grav, spring):
    """Fill ``kin[:3 na]`` with ``v_a^2`` and ``grav[:3 nm]`` with ``g_a x_a`` (float64,
    particle by particle, x y z: the memory order of numpy's ``V[:, alive]``, which is
    Fortran-ordered; the alive particles for ``kin``, the alive unpinned ones for ``grav``), and
    ``spring[:S]`` with ``scale (L - rest)^2`` of each spring ``springs (S, 2)`` at ``X (3, P)``;
    returns ``(na, nm)``. ``kin`` and ``grav`` hold at least ``3 P``."""
    P = X.shape[1]
    na = 0
    nm = 0
    for p in range(P):
        if not alive[p]:
            continue
        for a in range(3):
            v = np.float64(V[a, p])
            kin[3 * na + a] = v * v
        na += 1
        if not pinned[p]:
            for a in range(3):
                grav[3 * nm + a] = gravity[a] * np.float64(X[a, p])
            nm += 1
    for s in range(springs.shape[0]):
        ext = spring_length(X, springs[s, 0], springs[s, 1]) - rest_length[s]
        spring[s] = scale[s] * ext * ext
    return na, nm


@njit(cache=True, nogil=True)
def spring_stress(X, springs, rest_length, red, out):
    """``out[s] = float32(|L / rest - 1| / red)`` of each spring ``springs (S, 2)`` at
    ``X (3, P)`` (``L`` as :func:`~.checks.spring_lengths` computes it)."""
    for s in range(springs.shape[0]):
        length = spring_length(X, springs[s, 0], springs[s, 1])
        out[s] = np.float32(np.abs(length / rest_length[s] - 1.0) / red)


@njit(cache=True, nogil=True)
def particle_stress(stress, slot_spring, out):
    """``out[p]``: the mean of ``stress`` over particle ``p``'s springs (``slot_spring (K, P)``,
    -1 for none; 0 without any), summed in float32 slot by slot, divided in float64. ``out``
    starts at 0; the table is read row by row (its memory order)."""
    K, P = slot_spring.shape
    count = np.zeros(P, np.int64)
    for k in range(K):
        for p in range(P):
            s = slot_spring[k, p]
            if s >= 0:
                out[p] += stress[s]
                count[p] += 1
    for p in range(P):
        out[p] = np.float32(np.float64(out[p]) / np.float64(max(count[p], 1)))
