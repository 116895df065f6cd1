"""Simulator behaviour: effects assembly, watchdog, cuts, live parameters, implicit stability."""

from __future__ import annotations

import math

import numpy as np
import pytest

from softbody_server.errors import UserError
from softbody_server.physics import Simulator
from softbody_server.scene import BodySpec, Effects, Floor, Material, Scene, Selector


def block_scene(n=4, *, neighbours=26, precision="float32", **kw) -> Scene:
    effects = kw.pop("effects", Effects(gravity=(0.0, -9.81, 0.0)))
    return Scene(
        bodies=[BodySpec(block=(n, n, n), size=0.3, neighbours=neighbours, offset=(0, 0.5, 0))],
        material=kw.pop("material", Material(stiffness=300.0, damping=0.2, particle_mass=0.01)),
        effects=effects,
        precision=precision,
        **kw,
    )


def run(sim, frames=30):
    for _ in range(frames):
        sim.step()
    return np.array(sim.positions), np.array(sim.velocities)


def perturbed(sim, seed=0):
    rng = np.random.default_rng(seed)
    sim.set_state(velocities=rng.normal(0, 0.2, (sim.model.particle_count, 3)))
    return sim


def test_disabled_effects_are_bit_identical():
    base = Scene(**{**block_scene().__dict__})
    plain = perturbed(Simulator(base))
    off = block_scene(
        effects=Effects(
            gravity=(0.0, -9.81, 0.0),
            drag=0.0,
            velocity_clamp=0.0,
            global_force=(0.0, 0.0, 0.0),
            pins=[],
            forces=[],
        )  # fmt: skip
    )
    explicit_off = perturbed(Simulator(off))
    toggled = perturbed(Simulator(base))
    toggled.set_params(drag=0.3, velocity_clamp=5.0)
    toggled.set_local_force([0, 1], [1.0, 0, 0])
    toggled.set_global_force([0, 0.1, 0])
    toggled.set_params(drag=0.0, velocity_clamp=0.0)
    toggled.clear_local_force()
    toggled.set_global_force([0, 0, 0])
    assert toggled._arrays.effects == plain._arrays.effects
    x0, v0 = run(plain)
    for other in (explicit_off, toggled):
        x1, v1 = run(other)
        assert np.array_equal(x0, x1) and np.array_equal(v0, v1)
    # and an enabled effect does change the result
    dragged = perturbed(Simulator(block_scene(effects=Effects(gravity=(0, -9.81, 0), drag=0.2))))
    assert not np.array_equal(run(dragged)[0], x0)


def test_spring_damping_off_equals_zero_damping():
    a = Simulator(block_scene(effects=Effects(gravity=(0, -9.81, 0), spring_damping=False)))
    b = Simulator(block_scene(material=Material(stiffness=300.0, damping=0.0, particle_mass=0.01)))
    assert a.params.damping == 0.0
    assert np.array_equal(run(perturbed(a))[0], run(perturbed(b))[0])


def test_watchdog_catches_injected_nan():
    sim = Simulator(block_scene())
    run(sim, 5)
    good = np.array(sim.positions)
    sim.state.x[1, 7] = np.nan
    stats = sim.step()
    assert sim.paused and stats.paused and len(stats.events) == 1
    ev = sim.events[0]
    assert "non-finite" in ev.cause and ev.dt == sim.params.dt and "stiffness" in ev.params
    assert np.array_equal(np.array(sim.positions), good)
    assert np.isfinite(np.array(sim.positions)).all()
    assert sim.step().frames == 0  # paused: no-op
    sim.paused = False
    assert sim.step().frames == 1


def test_watchdog_catches_an_explosion():
    # far beyond the explicit stability limit: the explicit integrator, substeps fixed at 1
    sim = Simulator(block_scene(material=Material(stiffness=1e6, damping=0.0, particle_mass=1e-3),
                                substeps=1, integrator="semi-implicit-euler"))  # fmt: skip
    perturbed(sim)
    for _ in range(200):
        sim.step()
        if sim.paused:
            break
    assert sim.paused and sim.events
    assert np.isfinite(np.array(sim.positions)).all()
    assert np.isfinite(np.array(sim.velocities)).all()


def test_cut_mid_run_stays_finite():
    sim = Simulator(block_scene(n=5, effects=Effects(gravity=(0, -9.81, 0), floor=Floor())))
    run(sim, 20)
    v0 = sim.topology_version
    rest = sim.model.rest_positions
    idx = np.nonzero(rest[:, 0] > rest[:, 0].mean())[0]
    springs_before = sim.model.spring_count
    removed = sim.cut(idx)
    assert removed == len(idx) and sim.topology_version == v0 + 1
    assert not sim.alive[idx].any() and sim.alive.sum() == sim.model.particle_count - removed
    assert sim.model.spring_count < springs_before
    assert sim.alive[sim.model.springs].all()
    assert sim.model.alive[sim.model.cells[sim.model.cell_alive]].all()
    frozen_pos = np.array(sim.positions)[idx]
    run(sim, 50)
    assert not sim.events
    for arr in (sim.positions, sim.velocities, sim.spring_stress(), sim.particle_stress()):
        assert np.isfinite(np.asarray(arr)).all()
    assert np.isfinite(list(sim.energy().values())).all()
    assert np.array_equal(np.array(sim.positions)[idx], frozen_pos)
    assert sim.cut(idx) == 0  # already gone
    with pytest.raises(UserError, match="out of range"):
        sim.cut([10**6])


def test_cut_hides_mesh_faces():
    sim = Simulator.from_mesh("cube", resolution=4)
    faces = sim.visible_faces()
    run(sim, 3)
    rest = sim.model.rest_positions
    sim.cut(np.nonzero(rest[:, 0] > 0.6)[0])
    after = sim.visible_faces()
    assert 0 < len(after) < len(faces)
    run(sim, 10)
    verts, normals = sim.mesh_vertices()
    assert verts.dtype == np.float32 and np.isfinite(verts).all() and np.isfinite(normals).all()


def test_set_params_validation_and_live_changes():
    sim = Simulator(block_scene())
    for bad in (
        {"stiffness": float("nan")},
        {"stiffness": -1},
        {"particle_mass": 0},
        {"dt": 0.02},
        {"integrator": "leapfrog"},
        {"neighbours": 7},
        {"gravity": [0, 1]},
        {"substeps": 0},
        {"bogus": 1},
    ):
        with pytest.raises(UserError):
            sim.set_params(**bad)
    run(sim, 10)
    pos = np.array(sim.positions)
    v0 = sim.topology_version
    sim.set_params(neighbours=6)
    assert sim.model.neighbours == 6 and sim.topology_version == v0 + 1
    assert np.array_equal(np.array(sim.positions), pos)  # the state is kept
    n = 4
    assert sim.model.spring_count == 3 * n * n * (n - 1)
    sim.set_params(stiffness=800.0, damping=0.4, particle_mass=0.02, gravity=[0, -1, 0],
                   integrator="verlet")  # fmt: skip
    run(sim, 10)
    for name in ("rk4", "implicit-euler", "semi-implicit-euler"):
        sim.set_params(integrator=name)
        run(sim, 5)
    assert not sim.events and np.isfinite(np.array(sim.positions)).all()


def stiffness_lambda_max(lat) -> float:
    """Largest eigenvalue of the lattice's stiffness matrix per unit k (sparse Lanczos)."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as sla

    P = len(lat.particle_pos)
    i, j = lat.springs.T
    u = lat.particle_pos[j] - lat.particle_pos[i]
    u /= np.linalg.norm(u, axis=1)[:, None]
    rows, cols, vals = [], [], []
    for a in range(3):
        for b in range(3):
            w = u[:, a] * u[:, b]
            rows += [3 * i + a, 3 * j + a, 3 * i + a, 3 * j + a]
            cols += [3 * i + b, 3 * j + b, 3 * j + b, 3 * i + b]
            vals += [w, w, -w, -w]
    K = sp.coo_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(3 * P, 3 * P)
    ).tocsr()
    return float(sla.eigsh(K, k=1, which="LA", return_eigenvectors=False)[0])


@pytest.mark.parametrize("neighbours", [6, 18, 26])
def test_auto_substeps_follow_the_stability_estimate(neighbours):
    from softbody_server.geometry.lattice import block_lattice
    from softbody_server.physics.simulator import lattice_lambda_max

    assert lattice_lambda_max(6) == pytest.approx(4.0)  # the chain's omega^2 = 4 k / m per axis
    k, b, m = 1000.0, 0.05, 0.01
    scene = block_scene(n=6, neighbours=neighbours,
                        material=Material(stiffness=k, damping=b, particle_mass=m))  # fmt: skip
    sim = Simulator(scene)
    lam = stiffness_lambda_max(block_lattice(6, spacing=0.06, neighbours=neighbours))
    assert lam <= lattice_lambda_max(neighbours) + 1e-9  # a finite lattice stays below the bound
    omega, gamma = math.sqrt(lam * k / m), lam * b / m
    h_true = 4 / (gamma + math.sqrt(gamma**2 + 4 * omega**2))  # exact for the stiffest mode
    h = sim.params.dt / sim.substep_count()
    assert 0.6 * h_true < h <= h_true
    if neighbours > 6:  # (6 neighbours has no shear stiffness: a perturbed block folds up)
        # an undamped, perturbed block at the auto step stays bounded
        sim.set_params(damping=0.0)
        perturbed(sim)
        e0 = sim.energy()["total"]
        run(sim, 100)
        assert not sim.events and sim.energy()["total"] < 1.5 * e0
    stiffer = sim.substep_count()
    sim.set_params(stiffness=4 * k)
    assert sim.substep_count() >= 2 * stiffer - 1
    sim.set_params(integrator="implicit-euler")
    assert sim.substep_count() == 1


def test_implicit_stable_at_10ms_with_stiff_springs():
    scene = block_scene(
        n=5,
        material=Material(stiffness=1e5, damping=0.0, particle_mass=1e-3),
        effects=Effects(gravity=(0.0, -9.81, 0.0), floor=Floor()),
        integrator="implicit-euler",
        dt=0.01,
        substeps=1,
    )
    sim = perturbed(Simulator(scene))
    e0 = sim.energy()["total"]
    for _ in range(100):
        stats = sim.step()
    assert not sim.events and stats.substeps == 1
    assert sim.energy()["total"] <= e0 + 1e-9
    assert sim.max_speed() < 5.0
    assert np.array(sim.positions)[:, 1].min() >= 0.0 - 1e-6
    # the explicit scheme at the same step blows up (and the watchdog catches it)
    sim.set_params(integrator="semi-implicit-euler")
    sim.set_state(velocities=np.full((sim.model.particle_count, 3), 0.1))
    for _ in range(50):
        sim.step()
    assert sim.paused and sim.events


def test_floor_contact_and_pins():
    scene = block_scene(n=3, effects=Effects(gravity=(0, -9.81, 0), floor=Floor(height=0.2)))
    sim = Simulator(scene)
    run(sim, 150)
    y = np.array(sim.positions)[:, 1]
    assert y.min() >= 0.2 - 1e-6 and y.min() < 0.21
    scene = block_scene(n=3, effects=Effects(gravity=(0, -9.81, 0), pins=[Selector(above=0.79)]))
    sim = Simulator(scene)
    top = sim.model.pinned
    assert top.sum() == 9
    before = np.array(sim.positions)[top]
    run(sim, 50)
    assert np.array_equal(np.array(sim.positions)[top], before)
    assert np.array(sim.positions)[~top, 1].min() < 0.5  # the rest hangs


def test_drag_terminal_velocity():
    c, m, g = 0.05, 0.01, 9.81
    scene = Scene(
        bodies=[BodySpec(block=(1, 1, 1))],
        material=Material(particle_mass=m),
        effects=Effects(gravity=(0, -g, 0), drag=c),
        precision="float64",
        substeps=1,
    )
    sim = Simulator(scene)
    run(sim, 300)
    # linear drag: v_terminal = m g / c (the implicit drag update has the same fixed point);
    # the start-up transient decays by 1 / (1 + c h / m) per step
    rel = 2 * (1 + c * sim.params.dt / m) ** -300
    assert sim.velocities[0, 1] == pytest.approx(-m * g / c, rel=rel)


def test_velocity_clamp_and_local_force():
    scene = block_scene(n=3, effects=Effects(velocity_clamp=0.5))
    sim = Simulator(scene)
    sim.set_local_force(np.arange(27), [0, 0, 50.0])
    run(sim, 30)
    assert sim.max_speed() <= 0.5 * (1 + 1e-5)
    assert np.array(sim.positions)[:, 2].mean() > 0.05
    with pytest.raises(UserError):
        sim.set_local_force([0], [1, 2])


def test_float32_tracks_float64():
    a = perturbed(Simulator(block_scene(precision="float64")))
    b = perturbed(Simulator(block_scene(precision="float32")))
    xa, _ = run(a, 50)
    xb, _ = run(b, 50)
    assert b.positions.dtype == np.float32
    assert np.abs(xa - xb).max() < 1e-4  # [m]; float32 rounding ~1e-7 relative per step


def test_neighbourhood_change_on_a_mesh_matches_the_geometry_springs():
    """After a cut and each neighbourhood change, the springs are exactly the pairs of live
    particles one lattice direction apart (brute force over the grid), and the state is kept."""
    from softbody_server.geometry.lattice import directions

    sim = Simulator.from_mesh("torus", resolution=6, neighbours=26)
    run(sim, 5)
    sim.cut(np.arange(10, 20))
    pos = np.array(sim.positions)
    for n in (6, 18, 26):
        sim.set_params(neighbours=n)
        m = sim.model
        where = {tuple(g): i for i, g in enumerate(m.particle_grid) if m.alive[i]}
        expected = set()
        for g, i in where.items():
            for d in directions(n):
                j = where.get((g[0] + d[0], g[1] + d[1], g[2] + d[2]))
                if j is not None:
                    expected.add((min(i, j), max(i, j)))
        assert {tuple(s) for s in sim.model.springs} == expected
        assert np.array_equal(np.array(sim.positions), pos)
    run(sim, 5)
    assert not sim.events


def test_thread_tuner_follows_the_faster_choice():
    from softbody_server.physics.kernels.threads import ThreadTuner

    tuner = ThreadTuner(2)
    cost = {2: 8.0, 1: 2.6}  # a loaded machine: two threads wait at the barrier
    used = []
    for _ in range(200):
        t = tuner.choose()
        used.append(t)
        tuner.record(t, cost[t])
    assert tuner.best() == 1 and used[-20:].count(1) >= 17
    cost = {2: 1.3, 1: 2.6}  # the machine went idle: the periodic re-measurement notices
    for _ in range(200):
        t = tuner.choose()
        tuner.record(t, cost[t])
    assert tuner.best() == 2
    assert ThreadTuner(1).choose() == 1


def test_reset_restores_the_finalized_model_without_rebuilding():
    sim = Simulator(block_scene())
    model0, x0 = sim.model, np.array(sim.positions)
    springs0 = model0.springs.copy()
    run(sim, 5)
    sim.cut([0, 1, 2])
    assert sim.model is not model0 and np.array_equal(model0.springs, springs0)  # a new model
    assert model0.alive.all()  # the finalized one is never changed
    sim.reset()
    assert sim.model is model0 and np.array_equal(np.array(sim.positions), x0)
    sim.set_params(neighbours=6)
    sim.reset()  # live parameters stay: the reset model has the current neighbourhood
    assert sim.model.neighbours == 6 and model0.neighbours == 26


def test_warm_up_leaves_the_simulation_untouched():
    for integrator in ("semi-implicit-euler", "implicit-euler"):
        a = perturbed(Simulator(block_scene(integrator=integrator)))
        b = perturbed(Simulator(block_scene(integrator=integrator)))
        assert b.warm_up() > 0
        xa, va = run(a, 10)
        xb, vb = run(b, 10)
        assert np.array_equal(xa, xb) and np.array_equal(va, vb) and b.time == a.time


def _numpy_energy(sim) -> tuple[float, float, float]:
    """The kinetic, spring and gravity energy as numpy computed them before the compiled pass
    (the reference the pass must equal, bit for bit)."""
    m, p = sim.model, sim.params
    alive = m.alive
    v = sim.state.v[:, alive].astype(np.float64)
    x = sim.state.x[:, alive].astype(np.float64)
    kinetic = 0.5 * p.particle_mass * float((v * v).sum())
    ext = sim.spring_lengths() - m.rest_length
    spring = 0.5 * p.stiffness * float((m.stiffness_scale * ext * ext).sum())
    g = np.asarray(p.gravity, np.float64)
    gravity = -p.particle_mass * float((g[:, None] * x[:, ~m.pinned[alive]]).sum())
    return kinetic, spring, gravity


def _numpy_stresses(sim) -> tuple[np.ndarray, np.ndarray]:
    """The spring and particle stress as numpy computed them before the compiled passes."""
    m = sim.model
    strain = np.abs(sim.spring_lengths() / m.rest_length - 1.0)
    ss = (strain / 0.1).astype(np.float32)
    has = m.slot_spring >= 0
    vals = np.where(has, ss[np.maximum(m.slot_spring, 0)], 0).sum(axis=0)
    ps = (vals / np.maximum(has.sum(axis=0), 1)).astype(np.float32)
    return ss, ps


def _assert_outputs_as_numpy(sim) -> None:
    e = sim.energy()
    assert (e["kinetic"], e["spring"], e["gravity"]) == _numpy_energy(sim)
    ss, ps = _numpy_stresses(sim)
    assert sim.spring_stress().dtype == np.float32 == sim.particle_stress().dtype
    assert np.array_equal(sim.spring_stress(), ss) and np.array_equal(sim.particle_stress(), ps)
    assert ss.any() and ps.any()


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_the_compiled_outputs_equal_the_numpy_expressions_bit_for_bit(precision):
    """Pins, cuts (dead particles, fewer springs), per-spring stiffness scales, a moving body:
    the compiled passes of the energy and the stresses give the floats numpy's expressions gave
    (the viewers' values and the golden files do not move)."""
    effects = Effects(gravity=(0.3, -9.81, 0.1), pins=[Selector(above=0.79)])
    sim = perturbed(Simulator(block_scene(n=6, precision=precision, effects=effects)))
    sim.model.stiffness_scale[::3] = 1.7
    for cut in (None, list(range(40, 60))):
        if cut is not None:
            sim.cut(cut)
        run(sim, 5)
        _assert_outputs_as_numpy(sim)
        e = sim.energy()
        assert e["kinetic"] > 0 and e["spring"] > 0 and e["gravity"] != 0
    mesh = perturbed(Simulator.from_mesh("bunny", resolution=12))  # a carved lattice
    run(mesh, 3)
    _assert_outputs_as_numpy(mesh)
