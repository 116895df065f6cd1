"""The backward-Euler solvers (``vbd``, ``implicit-euler``) against closed forms and
conservation laws; tolerances from the step ``h`` or from the solver's own contraction."""

from __future__ import annotations

import math

import numpy as np
import pytest

from softbody_server.geometry.lattice import block_lattice
from softbody_server.params import Params
from softbody_server.physics import Simulator
from softbody_server.physics.builder import ModelBuilder
from softbody_server.physics.solvers.momentum import rigid_fit
from softbody_server.physics.solvers.vbd import DEFAULT_ITERATIONS
from softbody_server.physics.solvers.vbd.solver import colouring, spring_table
from softbody_server.scene import BodySpec, Effects, Floor, Material, Scene, Selector


def lattice(pos, grid, springs, rest, neighbours=6):
    """A model builder holding these particles and springs (any rest length)."""
    b = ModelBuilder()
    b.add_particles(pos, grid, springs, rest, neighbours=neighbours)
    return b


def simulator(lat, *, integrator="vbd", k=100.0, b=0.0, m=0.01, gravity=(0, 0, 0), dt=0.01,
              tol=1e-3, pins=()) -> Simulator:  # fmt: skip
    for sel in pins:
        lat.pin(np.asarray(sel.indices))
    model = lat.finalize("float64")
    params = Params(
        stiffness=k,
        damping=b,
        particle_mass=m,
        gravity=tuple(gravity),
        integrator=integrator,
        dt=dt,
        substeps=1,
        implicit_tolerance=tol,
        neighbours=model.neighbours,
    )
    return Simulator(model=model, params=params)


def block_sim(integrator, n=5, *, k=1.0e3, b=0.5, m=0.01, tol=1e-3, gravity=(0, 0, 0), floor=None):
    scene = Scene(
        name="free",
        bodies=[BodySpec(block=(n, n, n), size=0.4, neighbours=26, offset=(0, 0.5, 0))],
        material=Material(stiffness=k, damping=b, particle_mass=m),
        effects=Effects(gravity=gravity, spring_damping=b > 0, floor=floor),
        integrator=integrator,
        dt=0.01,
        substeps=1,
        precision="float64",
        implicit_tolerance=tol,
    )
    return Simulator(scene)


def test_parity_colouring_has_no_spring_inside_a_colour():
    lat = block_lattice((4, 5, 3), neighbours=26)
    active = np.ones(len(lat.particle_pos), bool)
    active[7] = False
    ptr, order = colouring(lat.particle_grid, active)
    assert ptr[-1] == active.sum() and sorted(order.tolist()) == np.nonzero(active)[0].tolist()
    colour = np.full(len(active), -1)
    for c in range(8):
        colour[order[ptr[c] : ptr[c + 1]]] = c
    s = lat.springs
    both = (colour[s[:, 0]] >= 0) & (colour[s[:, 1]] >= 0)
    assert not np.any(colour[s[both, 0]] == colour[s[both, 1]])
    rowptr, col, _, _ = spring_table(len(active), s, lat.rest_length, lat.stiffness_scale)
    assert rowptr[-1] == 2 * len(s)
    assert np.array_equal(np.diff(rowptr), np.bincount(s.ravel(), minlength=len(active)))


def test_free_fall_is_the_discrete_backward_euler_solution():
    g, h, n, v0 = -9.81, 0.01, 50, 0.3
    sim = simulator(lattice([[0, 1.0, 0]], [[0, 0, 0]], np.zeros((0, 2)), []), gravity=(0, g, 0))
    sim.set_state(velocities=[[0, v0, 0]])
    ys = []
    for _ in range(n):
        sim.step()
        ys.append(float(sim.positions[0, 1]))
    steps = np.arange(1, n + 1)
    exact = 1.0 + steps * h * v0 + h * h * g * steps * (steps + 1) / 2
    np.testing.assert_allclose(ys, exact, rtol=0, atol=1e-12)


def test_free_fall_of_a_stiff_block_keeps_its_shape():
    """k = 1e5 N/m, 1 g: a falling block is a rigid translation, exact for backward Euler."""
    sim = block_sim("vbd", 6, k=1.0e5, b=0.0, m=1e-3, gravity=(0, -9.81, 0))
    rest = np.asarray(sim.positions, float).copy()
    for _ in range(20):
        sim.step()
    t = 20
    drop = -9.81 * 0.01 * 0.01 * t * (t + 1) / 2
    np.testing.assert_allclose(np.asarray(sim.positions) - rest, [[0, drop, 0]] * len(rest),
                               atol=1e-10)  # fmt: skip


def test_two_particle_oscillator_is_backward_euler():
    """Relative coordinate of two particles on one spring: backward Euler's recurrence
    (1 + h^2 w^2) e+ = e + h u, u+ = (u - h w^2 e) / (1 + h^2 w^2), w^2 = 2 k / m."""
    k, m, h, L, stretch = 100.0, 0.01, 0.01, 0.1, 0.01
    lat = lattice([[0, 0, 0], [L + stretch, 0, 0]], [[0, 0, 0], [1, 0, 0]], [[0, 1]], [L])
    sim = simulator(lat, k=k, m=m, dt=h)
    w2 = 2 * k / m
    e, u, got, want = stretch, 0.0, [], []
    for _ in range(30):
        sim.step()
        e, u = (e + h * u) / (1 + h * h * w2), (u - h * w2 * e) / (1 + h * h * w2)
        got.append(sim.spring_lengths()[0] - L)
        want.append(e)
    # Gauss-Seidel on two particles contracts the error by rho = (k / (k + m / h^2))^2 per
    # sweep (each particle's 1D problem with its partner fixed); after the default sweeps the
    # step error is below rho^n of the step's motion (<= the stretch), accumulated over 30 steps
    rho = (k / (k + m / h**2)) ** 2
    tol = 30 * stretch * rho**DEFAULT_ITERATIONS
    np.testing.assert_allclose(got, want, rtol=0, atol=tol)
    assert abs(want[-1]) < 1e-6 * stretch  # and it really decayed (backward Euler damps)


def test_hanging_column_static_sag():
    n, L, k, m, g = 6, 0.1, 200.0, 0.01, 9.81
    lat = lattice([[0, i * L, 0] for i in range(n)], [[0, i, 0] for i in range(n)],
                  [[i, i + 1] for i in range(n - 1)], [L] * (n - 1))  # fmt: skip
    sim = simulator(lat, k=k, b=0.5, m=m, gravity=(0, -g, 0), pins=[Selector(indices=(n - 1,))])
    for _ in range(300):
        sim.step()
    assert sim.max_speed() < 1e-9
    # spring i (from the bottom) carries the weight of the i + 1 particles below it
    expected = (np.arange(n - 1) + 1) * m * g / k
    np.testing.assert_allclose(sim.spring_lengths() - L, expected, rtol=1e-6)


def momenta(sim):
    x = np.asarray(sim.positions, float)
    v = np.asarray(sim.velocities, float)
    m = sim.params.particle_mass
    return m * v.sum(axis=0), m * np.cross(x, v).sum(axis=0), v


@pytest.mark.parametrize(
    ("integrator", "tol"), [("vbd", 0), ("implicit-euler", 1e-3), ("implicit-euler", 1e-1)]
)
def test_internal_forces_conserve_momentum(integrator, tol):
    """A free body (no gravity, floor or pin) with random velocities for 1 s: linear momentum
    is conserved to round-off, and the angular momentum changes by exactly backward Euler's
    own ``h sum m v+ × v`` per step (zero for the exact flow), whatever the solve's tolerance."""
    sim = block_sim(integrator, tol=tol)
    rng = np.random.default_rng(0)
    sim.set_state(velocities=rng.normal(0, 0.5, (sim.model.particle_count, 3)))
    p0, l0, v0 = momenta(sim)
    h, m = sim.params.dt, sim.params.particle_mass
    # round-off allowance: 100 steps x 1e-12 of the sums of the particles' |momenta|
    x0 = np.asarray(sim.positions, float)
    p_scale = m * np.linalg.norm(v0, axis=1).sum()
    l_scale = m * (np.linalg.norm(x0, axis=1) * np.linalg.norm(v0, axis=1)).sum()
    for _ in range(100):
        _, la, va = momenta(sim)
        sim.step()
        _, lb, vb = momenta(sim)
        own = h * m * np.cross(vb, va).sum(axis=0)
        assert np.linalg.norm(lb - la - own) <= 1e-12 * l_scale
    p1, l1, _ = momenta(sim)
    assert np.linalg.norm(p1 - p0) <= 1e-10 * p_scale
    assert 0.9 * np.linalg.norm(l0) < np.linalg.norm(l1)  # really spinning still


def test_rigid_fit_zeroes_net_force_and_torque():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(3, 40))
    y = x + 0.05 * rng.normal(size=(3, 40))
    sel = np.ones(40, bool)
    rigid_fit(x, y, sel)
    np.testing.assert_allclose((x - y).sum(axis=1), 0, atol=1e-12)
    np.testing.assert_allclose(np.cross(x.T, (x - y).T).sum(axis=0), 0, atol=1e-12)


@pytest.mark.parametrize("k", [1.0e5, 1.0e6])
def test_stiff_block_dropped_pinned_cut_and_k_changed(k):
    """k up to 1e6 N/m at 10 ms: a block dropped on the floor, then half of it cut and k halved
    live; no watchdog event, no particle below the floor, the rest shape kept within 2 %."""
    sim = block_sim("vbd", 6, k=k, b=0.0, m=1e-3, gravity=(0, -9.81, 0),
                    floor=Floor(height=0.0, friction=0.8))  # fmt: skip
    e0 = sim.energy()["total"]
    for f in range(60):
        st = sim.step()
        assert not st.events
        assert sim.energy()["total"] <= e0 * (1 + 1e-6)
        if f == 30:
            rest = sim.model.rest_positions
            sim.cut(np.nonzero(rest[:, 0] < rest[:, 0].mean())[0])
            sim.set_params(stiffness=k / 2)
            e0 = sim.energy()["total"]
    alive = sim.alive
    x = np.asarray(sim.positions, float)[alive]
    assert x[:, 1].min() >= -1e-12
    rest = sim.model.rest_positions[alive]
    a, c = rest - rest.mean(0), x - x.mean(0)
    u, _, vt = np.linalg.svd(a.T @ c)
    rot = u @ np.diag([1, 1, np.sign(np.linalg.det(u @ vt))]) @ vt
    err = math.sqrt(((a @ rot - c) ** 2).sum(1).mean()) / np.ptp(rest, axis=0).max()
    assert err < 0.02


def test_auto_picks_the_cheaper_stable_method_and_follows_live_changes():
    """``auto``: explicit while its substeps cost less than one vbd step (20 substeps), vbd for
    stiffer; re-chosen after a live k or mass change; the choice is reported."""
    from softbody_server.physics.solvers import auto
    from softbody_server.scene import load_scene

    sim = block_sim("auto", 4, k=1.0e3, m=0.01)
    assert sim.integrator_in_use == "semi-implicit-euler"
    n = auto.explicit_substeps(sim.params.dt, sim.critical_step())
    assert n == sim.substep_count() <= auto.VBD_STEP_IN_SUBSTEPS
    sim.set_params(stiffness=1.0e5)
    assert sim.integrator_in_use == "vbd" and sim.substep_count() == 1
    assert sim.describe()["integrator"] == "auto"
    assert sim.describe()["integrator_in_use"] == "vbd"
    for _ in range(5):
        assert not sim.step().events
    sim.set_params(particle_mass=10.0)  # heavy particles: soft again
    assert sim.integrator_in_use == "semi-implicit-euler"
    scene = load_scene("stiff_block")
    assert scene.integrator == "auto"  # the bundled scene asks for it
    assert Simulator(scene).integrator_in_use == "vbd"  # 232 explicit substeps there


def test_a_cut_refreshes_the_sweep_grid_like_a_full_rebuild():
    """A cut only masks springs and particles in the sweeps' layout (no rebuild); the refreshed
    grid equals a fresh one, and a step from it is bit-identical to a fresh solver's."""
    from softbody_server.physics.solvers.vbd import VBDSolver
    from softbody_server.physics.solvers.vbd.grid import build_grid

    sim = block_sim("vbd", 6, k=1.0e4, b=0.0, m=1e-3, gravity=(0, -9.81, 0))
    for _ in range(3):
        sim.step()
    solver = sim.solver.vbd  # the VBDSolver inside the simulator's vbd solver
    old_grid = solver.grid
    sim.cut([0, 7, 100, 101, 215])
    sim.step()
    assert solver.grid is old_grid  # refreshed in place, not rebuilt
    part_of = np.zeros(sim.model.particle_count, np.int32)
    fresh = build_grid(sim.model, ~sim.model.frozen.astype(bool), part_of)
    for name in ("bits", "active", "order", "group", "perm"):  # the runs may stay wider
        np.testing.assert_array_equal(getattr(solver.grid, name), getattr(fresh, name))
    other = VBDSolver(sim.model)
    other.Vprev[...] = solver.Vprev
    outs = []
    for s in (solver, other):
        o = sim.state.copy()
        s.step(sim.state, o, 0.01, k=1.0e4, b=0.0, mass=1e-3, gravity=(0, -9.81, 0),
               global_force=np.zeros(3), drag=0.0, vmax=0.0, floor=None)  # fmt: skip
        outs.append(o.x.copy())
    np.testing.assert_array_equal(outs[0], outs[1])
