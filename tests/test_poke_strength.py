"""The default push is set from the body, so a default click visibly moves the default bunny.

The bunny that ``softbody serve`` starts with is settled on the floor first; then the viewer's
default click (its pick rule at the default pick radius, its strength, along the default
camera's view direction, for :data:`CLICK_FORCE_SECONDS`) is compared frame by frame with an
unpushed twin started from the same state, so the body's own remaining motion cancels out.
"""

from __future__ import annotations

import numpy as np
import pytest

from softbody_server.server.viewer.panel import pick_radius, strength_slider
from softbody_server.server.viewer.picking import (
    CLICK_FORCE_SECONDS,
    PATCH_STIFFNESS,
    patch_count,
    pick_particles,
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


def _rigid_residual(x: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``x`` minus the rigid motion of ``ref`` best fitting it (Kabsch), and the rotation."""
    cx, cr = x.mean(axis=0), ref.mean(axis=0)
    u, _, vt = np.linalg.svd((ref - cr).T @ (x - cx))
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    rot = vt.T @ d @ u.T
    return x - ((ref - cr) @ rot.T + cx), rot


def test_a_default_click_visibly_moves_the_default_bunny_and_it_springs_back():
    from softbody_server.runtime.builder import default_builder

    sim = default_builder("bunny")  # what `softbody serve` starts with
    for _ in range(600):  # settle on the floor
        sim.step()
        if sim.max_speed() < 0.02:
            break
    rest = np.asarray(sim.positions, np.float64).copy()
    lo, hi = rest.min(axis=0), rest.max(axis=0)
    size = float((hi - lo).max())
    a = sim.model.cell_size
    p = sim.params
    strength = push_strength(particle_count=sim.model.particle_count,
                             particle_mass=p.particle_mass, gravity=p.gravity,
                             stiffness=p.stiffness, cell_size=a, size=size)  # fmt: skip
    # The viewer's default camera (server.viewer.nodes.frame_body) and its centre ray.
    centre = (lo + hi) / 2
    eye = centre + [0.0, 0.5 * size, 1.9 * size]
    d = (centre - [0.0, 0.1 * size, 0.0]) - eye
    d /= np.linalg.norm(d)
    idx, hit = pick_particles(rest, np.asarray(sim.alive), eye, d, hit_radius=a,
                              radius=pick_radius(a))  # fmt: skip
    assert hit is not None and len(idx) >= 8

    start = (rest.copy(), np.asarray(sim.velocities, np.float64).copy())
    click = round(CLICK_FORCE_SECONDS / p.dt)

    def run(force: float) -> np.ndarray:
        sim.set_state(positions=start[0], velocities=start[1])
        if force:
            sim.set_local_force(idx, force * d)
        out = []
        for frame in range(click + 150):
            if frame == click:
                sim.clear_local_force()
            sim.step()
            out.append(np.asarray(sim.positions, np.float64).copy())
        return np.array(out)

    twin, pushed = run(0.0), run(strength)
    assert not sim.paused, "the watchdog tripped"
    moved = np.linalg.norm((pushed - twin)[:, idx].mean(axis=1), axis=1) / size
    # Visible: the clicked patch moves >= 5 % of the size relative to the unpushed twin...
    print(f"strength {strength} N x {len(idx)}: peak {moved.max():.4f}, end {moved[-1]:.4f}")
    assert moved.max() >= 0.05, moved.max()
    # ...and the body springs back (it neither slid away nor tipped over).
    assert moved[-1] <= 0.015, moved[-1]
    # The deformation alone (the rigid motion fitted out) is the static closed form's dent
    # F / k_patch within a factor 2 while the force is on.
    dent = []
    for f in range(click):
        res, rot = _rigid_residual(pushed[f], twin[f])
        dent.append(float(res[idx].mean(axis=0) @ (rot @ d)))
    predicted = strength * len(idx) / (PATCH_STIFFNESS * p.stiffness * pick_radius(a) / a)
    print(f"deformation {max(dent):.5f} m, predicted {predicted:.5f} m")
    assert 0.5 * predicted <= max(dent) <= 2.0 * predicted, (max(dent), predicted)
