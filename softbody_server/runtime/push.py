"""A click's push: the default pick radius, the push/pull strength set from the body, and the
strength slider's range.

Runtime-level (no viewer dependency): the browser viewer sets its controls from these, and
:mod:`~softbody_server.runtime.wire` sends the same values to native clients (``Params``).
"""

from __future__ import annotations

import math

import numpy as np

CLICK_FORCE_SECONDS = 0.3
"""A click's push or pull lasts this long [s]."""

PATCH_STIFFNESS = 11.7
"""``k_patch / (k R / a)``: the static stiffness [N/m] of a surface patch of radius ``R`` pushed
as a whole, for springs ``k`` [N/m] at spacing ``a`` [m]. Elastic half-space (Boussinesq): the
mean deflection of a uniformly loaded disc is ``16 (1 - nu^2) F / (3 pi^2 E R)``, so
``k_patch`` grows like ``E R`` with the lattice's ``E`` like ``k / a``; the factor is measured on
the default bunny (26 neighbours, volume term on: 14 N over 14 particles dent it by 1.6 mm once
its rigid motion is fitted out, ``k_patch`` = 17.5 k at R = 1.5 a)."""

DENT_TARGET = 0.08
"""The static dent [fraction of the body's size] the default strength aims at..."""

SHOVE_FRACTION = 0.6
"""...but a push totals at most this fraction of the body's weight: a body resting on the floor
and pushed harder slides or tips over (the default bunny tips at about 0.85 of its weight)."""

FLOAT_SHIFT = 0.05
"""Without gravity, a click moves the free body by at most this fraction of its size."""


def pick_radius(cell_size: float) -> float:
    """The default pick radius [m]: at least 1.5 lattice cells (a click always catches a few
    particles), and never below 0.08 m."""
    return round(max(0.08, 1.5 * float(cell_size or 0.0)), 2)


def patch_count(radius: float, cell_size: float) -> int:
    """Lattice particles within ``radius`` [m] of a surface particle, on the body's side of a
    flat surface (the particles a click catches on a flat face of a full lattice)."""
    a = float(cell_size)
    if not (a > 0 and radius >= 0):
        return 1
    n = int(radius / a)
    g = np.arange(-n, n + 1)
    i, j, k = np.meshgrid(g, g, g[g <= 0], indexing="ij")
    return int(np.count_nonzero((i * i + j * j + k * k) * a * a <= radius * radius * (1 + 1e-9)))


def push_strength(
    *,
    particle_count: int,
    particle_mass: float,
    gravity,
    stiffness: float,
    cell_size: float,
    size: float,
    radius: float | None = None,
) -> float:
    """The default push/pull strength [N per particle] for a body: enough for a visible dent
    (:data:`DENT_TARGET` of ``size`` against :data:`PATCH_STIFFNESS`), but a click's total
    force no more than :data:`SHOVE_FRACTION` of the body's weight (or, without gravity, one
    that moves the free body :data:`FLOAT_SHIFT` of its size during the click).

    ``radius``: the pick radius [m] (default :func:`pick_radius`)."""
    a = float(cell_size) if cell_size and cell_size > 0 else 0.05
    r = pick_radius(a) if radius is None else float(radius)
    n = patch_count(r, a)
    mass = max(int(particle_count), 1) * float(particle_mass)
    g = float(np.linalg.norm(np.asarray(gravity, np.float64)))
    dent = PATCH_STIFFNESS * float(stiffness) * (r / a) * DENT_TARGET * float(size)
    if g > 0:
        shove = SHOVE_FRACTION * mass * g
    else:
        shove = 2.0 * mass * FLOAT_SHIFT * float(size) / CLICK_FORCE_SECONDS**2
    return nice(min(dent, shove) / n)


def nice(value: float) -> float:
    """``value`` to two significant digits (GUI values)."""
    if not (value > 0 and math.isfinite(value)):
        return 0.0
    return float(f"{value:.2g}")


def strength_slider(strength: float) -> dict:
    """Slider kwargs for the push strength [N per particle]: 0 to ten times the body's default
    ``strength`` (so the range follows the body), in steps of a fiftieth of it."""
    s = max(float(strength), 1e-6)
    hi = nice(10 * s)
    step = nice(hi / 500)
    return {"min": 0.0, "max": hi, "step": step, "initial_value": min(s, hi)}
