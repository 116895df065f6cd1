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


@pytest.fixture(scope="module")
def click():
    return DefaultClick()  # the bunny `softbody serve` starts with, settled on the floor


def test_a_default_click_visibly_moves_the_default_bunny_and_it_springs_back(click):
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


def _deformation(click):
    """The default click's deformation per frame (``DefaultClick.deformation``: the picked
    patch against the best rigid fit of the whole body, over the body's size), pushed, and its
    unpushed twin's (the settled body's own sag and creep)."""
    pushed = click.run(click.strength)
    assert not click.sim.paused, "the watchdog tripped"
    twin = click.run(0.0)
    return click.deformation(pushed), click.deformation(twin)


def test_a_default_clicks_deformation_is_the_static_dent_and_springs_back(click):
    """Deformation, not motion: while the force is on the patch is dented by the static closed
    form ``F / k_patch`` (its local response is faster than a frame), and the dent springs back
    after the release."""
    pushed, twin = _deformation(click)
    on = slice(0, click.click_frames)
    peak = float((pushed - twin)[on].max())
    predicted = click.predicted_dent(click.strength) / click.size
    print(f"peak deformation {100 * peak:.2f} % of the size, closed form {100 * predicted:.2f} %")
    assert 0.5 * predicted <= peak <= 2.0 * predicted, (peak, predicted)
    assert abs(pushed[-1] - twin[-1]) <= 0.1 * peak, (pushed[-1], twin[-1], peak)


@pytest.mark.xfail(
    strict=True,
    reason="issue 14's 5 % dent is unmet: the default bunny's patch "
    "needs ~30 N per particle (9x the body's weight on 14 particles) for it, and "
    "any push that long shoves the body away (the strength is weight-capped)",
)
def test_a_default_click_dents_the_default_bunny_by_5_percent(click):  # fmt: skip
    pushed, twin = _deformation(click)
    assert float((pushed - twin).max()) >= 0.05
