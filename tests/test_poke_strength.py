"""A click is a balanced push set from the body, so a default click visibly dents the default
bunny and it springs back.

A click's push has its rigid-body part taken out over the body around it
(``Simulator.set_local_force(..., balanced=True)``, ``physics.control.balanced_push``): no net
force or torque, so it dents the body instead of throwing it. Checked here against closed forms
(momentum unchanged to rounding; the static stretch of a chain; the energy bound) under every
integrator. Then the bunny that ``softbody serve`` starts with is settled on the floor; the
viewer's default click (its pick rule at the default pick radius, its strength, along the
default camera's view direction, for :data:`CLICK_FORCE_SECONDS`) is compared frame by frame
with an unpushed twin started from the same state, so the body's own remaining motion cancels
out (``live.DefaultClick``, which ``scripts/bench_poke.py`` measures too).
"""

from __future__ import annotations

import numpy as np
import pytest
from live import DefaultClick
from test_hard_cases import SHAPE_TOL, Tracker, make_sim, shape_error

from softbody_server.params import INTEGRATORS
from softbody_server.physics import Simulator
from softbody_server.physics.control import balanced_push
from softbody_server.scene import BodySpec, Effects, Material, Scene
from softbody_server.server.viewer.panel import strength_slider
from softbody_server.server.viewer.picking import (
    DENT_TARGET,
    PATCH_STIFFNESS,
    SLIDER_RANGE,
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
    base = dict(stiffness=500.0, cell_size=0.1, size=1.0)
    s = push_strength(**base)
    # The static dent target against the patch stiffness, over the 14-particle patch.
    assert s == pytest.approx(PATCH_STIFFNESS * 500.0 * 1.5 * DENT_TARGET * 1.0 / 14, rel=0.03)
    assert push_strength(**{**base, "stiffness": 1000.0}) == pytest.approx(2 * s, rel=0.03)
    assert push_strength(**{**base, "size": 0.5}) == pytest.approx(0.5 * s, rel=0.03)
    # A balanced click neither slides nor lifts the body: its weight does not cap the strength.
    weight = dict(particle_count=500, particle_mass=0.01, gravity=(0, -9.81, 0))
    assert push_strength(**base, **weight) == s
    assert push_strength(**base, **{**weight, "gravity": (0, 0, 0)}) == s
    limits = strength_slider(s)
    assert limits["min"] == 0 and limits["max"] == pytest.approx(SLIDER_RANGE * s, rel=0.03)
    assert limits["min"] <= limits["initial_value"] <= limits["max"]


def test_a_balanced_push_has_no_net_force_or_torque():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(40, 3))
    f = np.zeros((40, 3))
    f[:5] = rng.normal(size=3)  # a patch pushed one way
    b = balanced_push(f, x)
    scale = np.abs(f).sum()
    assert np.abs(b.sum(axis=0)).max() <= 1e-12 * scale
    for origin in (np.zeros(3), rng.normal(size=3)):  # about any point
        assert np.abs(np.cross(x - origin, b).sum(axis=0)).max() <= 1e-12 * scale
    # the patch keeps most of its push; a rigid-body force field is taken out entirely
    assert np.all(np.einsum("ij,ij->i", b[:5], f[:5]) > 0)
    rigid = np.array([1.0, 2, 3]) + np.cross([0.5, -1, 2], x - x.mean(axis=0))
    assert np.abs(balanced_push(rigid, x)).max() <= 1e-12
    # one particle: nothing to push against; a line: no torque about its axis either
    assert np.all(balanced_push(f[:1], x[:1]) == 0)
    line = np.outer(np.arange(4.0), [1.0, 0, 0])
    b = balanced_push(np.array([[0, 1.0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]]), line)
    assert np.abs(b.sum(axis=0)).max() <= 1e-12 and np.abs(np.cross(line, b).sum(0)).max() < 1e-12


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_a_balanced_push_conserves_momentum_and_dents_in_place(integrator):
    """A free block (no gravity, no floor) pushed on one corner patch, balanced, for 0.3 s:
    its momentum stays as it was to rounding (zero net force in every frame), its angular
    momentum nearly (the torque is zero at each frame's start), its centre of mass does not
    move, and the dent springs back."""
    sim = make_sim(integrator, (5, 5, 5), k=1.0e3, m=1.0e-2, b=1.0)
    x0 = np.array(sim.positions, np.float64)
    corner = np.flatnonzero(np.linalg.norm(x0 - x0.max(axis=0), axis=1) <= 0.15)
    force = np.array([-15.0, -10.0, -5.0])
    com0, m = x0.mean(axis=0), sim.params.particle_mass
    sim.set_local_force(corner, force, balanced=True)
    plain_impulse = np.linalg.norm(force) * len(corner) * 0.3
    dent = 0.0
    for frame in range(30):
        sim.step()
        x, v = np.asarray(sim.positions, np.float64), np.asarray(sim.velocities, np.float64)
        assert np.abs(m * v.sum(axis=0)).max() <= 1e-9 * plain_impulse, frame
        assert np.linalg.norm(x.mean(axis=0) - com0) <= 1e-9
        dent = max(dent, float(np.linalg.norm((x - x0)[corner].mean(axis=0))))
    angular = m * np.cross(x - x.mean(axis=0), v).sum(axis=0)
    lever = np.linalg.norm(x0[corner].mean(axis=0) - com0)
    assert np.linalg.norm(angular) <= 0.02 * lever * plain_impulse, angular
    assert dent > 0.005  # it dented (5 % of a cell)
    sim.clear_local_force()
    for _ in range(200):
        sim.step()
    assert shape_error(sim) < SHAPE_TOL


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_a_balanced_pull_stretches_a_chain_by_its_closed_form(integrator):
    """Closed form: a free chain of 12 particles (no volume term), its end pulled by ``F``,
    balanced over the support's ``n`` particles by ``-F/n`` each (no torque: on the axis): the
    springs carry ``F (n - i) / n`` between particles ``i - 1`` and ``i`` of the support, so the
    static stretch is ``F (n - 1) / (2 k)``. (A bar of several 6-neighbour chains has
    zero-energy shear modes; vbd wanders along them.) vbd's fixed sweeps per step stop short of
    the equilibrium: 1 % off on a plain pull of both ends, 6 % here."""
    k, F = 1.0e3, 2.0
    scene = Scene(
        name="chain",
        bodies=[BodySpec(block=(12, 1, 1), size=1.1, neighbours=6)],
        material=Material(stiffness=k, damping=2.0, particle_mass=1.0e-2),
        effects=Effects(gravity=(0.0, 0.0, 0.0), floor=None, volume=None),
        integrator=integrator,
        dt=0.01,
        precision="float64",
    )
    sim = Simulator(scene)
    x0 = np.array(sim.positions, np.float64)
    end = np.flatnonzero(x0[:, 0] >= x0[:, 0].max() - 1e-9)
    sim.set_local_force(end, (F, 0.0, 0.0), balanced=True)
    loaded = np.flatnonzero(sim.state.f_ext[0] != 0)
    layers = len(np.unique(np.round(x0[loaded, 0], 6)))
    assert 1 < layers < 12  # the support is the bar's end, not all of it
    for _ in range(300):
        sim.step()
    x = np.asarray(sim.positions, np.float64)
    stretch = float(x[end, 0].mean() - x[loaded, 0].min()) - float(
        x0[end, 0].mean() - x0[loaded, 0].min()
    )
    rel = 0.08 if integrator == "vbd" else 0.01
    assert stretch == pytest.approx(F * (layers - 1) / (2 * k), rel=rel)


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_a_hard_balanced_push_on_the_floor_makes_no_energy_and_springs_back(integrator):
    """The hard-case energy bound ``E <= E0 + W`` (``W`` the work of every particle's external
    force, the balance included) for a hard balanced push on a block resting on the floor,
    then it settles back to its rest shape."""
    sim = make_sim(integrator, (4, 4, 4), k=1.0e3, b=1.0, gravity=(0, -9.81, 0), floor=True)
    tr = Tracker(sim)
    tr.settle(0.3)
    x = np.asarray(sim.positions, np.float64)
    top = np.flatnonzero(np.linalg.norm(x - [x[:, 0].mean(), x[:, 1].max(), 0.3], axis=1) <= 0.15)
    sim.set_local_force(top, (0.0, -4.0, -8.0), balanced=True)
    tr.step(30)
    assert tr.work > 0.01  # the push did work on the body
    sim.clear_local_force()
    tr.settle(1.5)
    assert shape_error(sim) < SHAPE_TOL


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


def test_a_default_click_dents_the_default_bunny_by_5_percent(click):
    """Issue 14: the default click's deformation peaks at >= 5 % of the bunny's size."""
    pushed, twin = _deformation(click)
    peak = float((pushed - twin).max())
    print(f"peak deformation {100 * peak:.2f} % of the size")
    assert peak >= 0.05
