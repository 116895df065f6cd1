"""A click's push: the default pick radius, the push/pull strength set from the body, and the
strength slider's range; the global force's default strength (set from the particle weight).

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

DENT_TARGET = 0.055
"""The static dent ``F / k_patch`` [fraction of the body's size] of a default click. A click is
a *balanced* push (``Simulator.set_local_force(..., balanced=True)``: no net force or torque
on the body), so its strength is not capped by the body's weight: it neither slides nor tips
the body over. Measured peaks on the default bunny (``scripts/bench_poke.py``): 7.2 % of the
size under the explicit integrators (a step load overshoots its static dent), 5.3-5.4 % under
implicit-euler and vbd (they damp the overshoot); the 5 % of issue 14 under every integrator."""

SLIDER_RANGE = 3.0
"""The strength slider runs from 0 to this many times the body's default: 3x dents the default
bunny by about a third of its size and it still springs back (it walks off 4-20 % of its size);
at 4x the patch folds in and the body tumbles away."""


GLOBAL_ACCELERATION = 1.5
"""The default global force (G / X / Y, the global force toggle) per particle, in units of a
particle's standard weight ``m g0``: 1.5 g0. Under gravity a lift pulse then accelerates the
body up at ``0.5 g0``; the 0.35 s pulse of a button click raises it by ``0.5 g0 t^2 / 2`` =
0.30 m while it lasts and coasts ``(0.5 g0 t)^2 / (2 g0)`` = 0.15 m higher (0.45 m in all, about
half a body), and press down (X) loads it against the floor with 2.5 times its weight. The
push strength (tens of N per particle, set for a dent) would throw the body at hundreds of
m/s: the global force acts on every particle, so it is set from the weight, not the dent."""

GLOBAL_SLIDER_RANGE = 10.0
"""The global force slider runs from 0 to this many times its default (to 15 g0): pressed down
at the top, the default bunny stands 8 % lower (about 0.5 % per weight on the floor); lifted,
it flies off."""

STANDARD_GRAVITY = 9.81
"""``g0`` [m/s^2]: the global force is set from it also in a scene without gravity."""


def global_strength(particle_mass: float) -> float:
    """The default global force [N per particle] for particles of ``particle_mass`` [kg]:
    :data:`GLOBAL_ACCELERATION` times their standard weight."""
    return nice(GLOBAL_ACCELERATION * STANDARD_GRAVITY * float(particle_mass))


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
    stiffness: float,
    cell_size: float,
    size: float,
    radius: float | None = None,
    particle_count: int | None = None,
    particle_mass: float | None = None,
    gravity=None,
) -> float:
    """The default push/pull strength [N per particle] of a click on a body: the force whose
    static dent ``F / k_patch`` (:data:`PATCH_STIFFNESS`) is :data:`DENT_TARGET` of ``size``,
    over the particles a click catches (:func:`patch_count`).

    ``radius``: the pick radius [m] (default :func:`pick_radius`). ``particle_count``,
    ``particle_mass``, ``gravity``: the body's weight, which capped the strength while a click
    was a plain force (it slid or tipped the body over); a balanced click does not depend on
    it, and they are accepted so that a caller can describe the body whole."""
    a = float(cell_size) if cell_size and cell_size > 0 else 0.05
    r = pick_radius(a) if radius is None else float(radius)
    dent = PATCH_STIFFNESS * float(stiffness) * (r / a) * DENT_TARGET * float(size)
    return nice(dent / patch_count(r, a))


def nice(value: float) -> float:
    """``value`` to two significant digits (GUI values)."""
    if not (value > 0 and math.isfinite(value)):
        return 0.0
    return float(f"{value:.2g}")


def strength_slider(strength: float, span: float = SLIDER_RANGE) -> dict:
    """Slider kwargs for the push strength [N per particle]: 0 to ``span``
    (:data:`SLIDER_RANGE`; the global force's: :data:`GLOBAL_SLIDER_RANGE`) times the body's
    default ``strength`` (so the range follows the body), in 500 steps."""
    s = max(float(strength), 1e-6)
    hi = nice(span * s)
    step = nice(hi / 500)
    return {"min": 0.0, "max": hi, "step": step, "initial_value": min(s, hi)}
