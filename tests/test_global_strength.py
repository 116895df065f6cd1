"""The global force (the viewers' toggle, G / X / Y) has its own strength, set from the particle
weight: a lift pulse raises the default bunny by about half a metre, it does not throw it.

The push strength is set for a dent of the picked particles (35 N per particle on the bunny);
on every particle it would throw the body at over 1000 m/s. The global strength is
``GLOBAL_ACCELERATION`` (1.5) times a particle's standard weight: the body's centre of mass
accelerates at ``F / m - g`` while a lift pulse lasts (the closed form, checked off the floor)
and rises by ``(a - g) t^2 / 2 + ((a - g) t)^2 / (2 g)`` in all (floor and springs aside).
"""

from __future__ import annotations

import numpy as np
import pytest
from live import DefaultClick

from softbody_server.params import SCHEMA
from softbody_server.runtime.push import (
    GLOBAL_ACCELERATION,
    GLOBAL_SLIDER_RANGE,
    STANDARD_GRAVITY,
    global_strength,
    strength_slider,
)
from softbody_server.server.viewer.forces import PULSE_SECONDS


@pytest.fixture(scope="module")
def bunny():
    return DefaultClick()


def _lift(click, strength: float, frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Centre-of-mass height (above the settled one) and vertical speed per frame, the force
    on for ``frames`` frames, then off until the body falls back (or 300 frames)."""
    sim = click.sim
    sim.set_state(positions=click.rest, velocities=click.velocities)
    sim.paused = False
    y0 = float(click.rest[:, 1].mean())
    sim.set_global_force(np.array([0.0, strength, 0.0]))
    ys, vs = [], []
    try:
        for frame in range(frames + 300):
            if frame == frames:
                sim.set_global_force(np.zeros(3))
            sim.step()
            ys.append(float(np.asarray(sim.positions)[:, 1].mean()) - y0)
            vs.append(float(np.asarray(sim.velocities)[:, 1].mean()))
            if frame > frames and vs[-1] < 0:
                break
    finally:
        sim.set_global_force(np.zeros(3))
    return np.array(ys), np.array(vs)


def test_the_default_is_the_weight_times_the_acceleration():
    assert global_strength(0.01) == pytest.approx(GLOBAL_ACCELERATION * STANDARD_GRAVITY * 0.01,
                                                  rel=0.05)  # fmt: skip
    assert global_strength(0.01) == SCHEMA["global_strength"].default
    assert global_strength(2.0) == pytest.approx(100 * global_strength(0.02))
    assert strength_slider(0.15, GLOBAL_SLIDER_RANGE)["max"] == pytest.approx(1.5)


def test_a_lift_pulse_accelerates_the_body_at_f_over_m_minus_g(bunny):
    sim = bunny.sim
    m, g, dt = sim.params.particle_mass, -float(sim.params.gravity[1]), sim.params.dt
    assert g > 9
    s = global_strength(m)
    assert s < 0.1 * bunny.strength  # not the push strength
    frames = round(PULSE_SECONDS / dt)
    ys, vs = _lift(bunny, s, frames)
    a = s / m - g
    # the centre of mass's acceleration while the force is on, off the floor (second half)
    t = dt * np.arange(1, frames + 1)
    half = slice(frames // 2, frames)
    accel = 2 * np.polyfit(t[half], ys[:frames][half], 2)[0]
    assert accel == pytest.approx(a, rel=0.02)
    assert vs[frames - 1] == pytest.approx(a * frames * dt, rel=0.1)  # the speed at release
    # the rise: the closed form within 15 % (the settled body's springs give a little back)
    tp = frames * dt
    closed = a * tp**2 / 2 + (a * tp) ** 2 / (2 * g)
    assert 0.4 < closed < 0.6
    assert vs[-1] < 0, "the body did not come back down"
    assert ys.max() == pytest.approx(closed, rel=0.15)
