"""The default push is set from the body, so a default click visibly moves the default bunny.

The bunny that ``softbody serve`` starts with is settled on the floor first; then the viewer's
default click (its pick rule at the default pick radius, its strength, along the default
camera's view direction, for :data:`CLICK_FORCE_SECONDS`) is compared frame by frame with an
unpushed twin started from the same state, so the body's own remaining motion cancels out
(``live.DefaultClick``, which ``scripts/bench_poke.py`` measures too).
"""

from __future__ import annotations

import pytest
from live import DefaultClick

from softbody_server.server.viewer.panel import strength_slider
from softbody_server.server.viewer.picking import (
    CLICK_FORCE_SECONDS,
    PATCH_STIFFNESS,
    patch_count,
    push_strength,
)

pytestmark = pytest.mark.slow


def test_patch_count_is_the_half_ball_of_lattice_points():
    # R = 1.5 a: the particle, its 4 in-plane and 1 inward face neighbours, 4 in-plane and 4
    # inward edge neighbours (the body diagonals at sqrt(3) a are outside).
    assert patch_count(0.15, 0.1) == 14
    assert patch_count(0.1, 0.1) == 6
    assert patch_count(0.05, 0.1) == 1


def test_strength_follows_the_body():
    base = dict(particle_count=500, particle_mass=0.01, gravity=(0, -9.81, 0), stiffness=500.0,
                cell_size=0.1, size=1.0)  # fmt: skip
    s = push_strength(**base)
    # Weight-limited for the default material: 0.6 of the weight over the 14-particle patch.
    assert s == pytest.approx(0.6 * 500 * 0.01 * 9.81 / 14, rel=0.03)
    assert push_strength(**{**base, "particle_mass": 0.02}) == pytest.approx(2 * s, rel=0.03)
    # A soft body is dent-limited: the static dent target against the patch stiffness.
    soft = push_strength(**{**base, "stiffness": 1.0})
    assert soft == pytest.approx(PATCH_STIFFNESS * 1.0 * 1.5 * 0.08 / 14, rel=0.03)
    # Without gravity: the free body moves 5 % of its size during a click.
    free = push_strength(**{**base, "gravity": (0, 0, 0)})
    assert free * 14 == pytest.approx(2 * 5.0 * 0.05 / CLICK_FORCE_SECONDS**2, rel=0.03)
    limits = strength_slider(s)
    assert limits["min"] == 0 and limits["max"] == pytest.approx(10 * s, rel=0.03)
    assert limits["min"] <= limits["initial_value"] <= limits["max"]


def test_a_default_click_visibly_moves_the_default_bunny_and_it_springs_back():
    click = DefaultClick()  # the bunny `softbody serve` starts with, settled on the floor
    idx, strength = click.picked, click.strength
    assert click.hit is not None and len(idx) >= 8
    twin = click.run(0.0)
    assert not click.sim.paused, "the watchdog tripped"
    pushed = click.run(strength)
    assert not click.sim.paused, "the watchdog tripped"
    moved = click.moved(pushed, twin)
    # Visible: the clicked patch moves >= 5 % of the size relative to the unpushed twin...
    print(f"strength {strength} N x {len(idx)}: peak {moved.max():.4f}, end {moved[-1]:.4f}")
    assert moved.max() >= 0.05, moved.max()
    # ...and the body springs back (it neither slid away nor tipped over).
    assert moved[-1] <= 0.015, moved[-1]
    # The deformation alone (the rigid motion fitted out) is the static closed form's dent
    # F / k_patch within a factor 2 while the force is on.
    dent, predicted = click.dent(pushed, twin), click.predicted_dent(strength)
    print(f"deformation {dent:.5f} m, predicted {predicted:.5f} m")
    assert 0.5 * predicted <= dent <= 2.0 * predicted, (dent, predicted)
