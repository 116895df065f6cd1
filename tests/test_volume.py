"""Inversion recovery, ``[effects.volume]`` (issue 12): every integrator brings a body back.

The issue's 5×5×5 block (26 neighbours, 0.4 m, k = 500 N/m, b = 0.5 N s/m, 10 g particles).
Shape error = largest distance from the best *proper* rigid fit of the rest shape, relative to
the size. Without the term the poked block stays tangled (111-148 %) and the hard drop folds it
(30 %); with it every case ends within 2 %.
"""

from __future__ import annotations

import numpy as np
import pytest

from softbody_server.params import INTEGRATORS
from softbody_server.physics.simulator import Simulator
from softbody_server.physics.volume import VOLUME_ALPHA, build_volume_term
from softbody_server.scene import load_scene

SIZE = 0.4
SCENE = """
name = "inversion"
[simulation]
integrator = "{integrator}"
dt = 0.01
substeps = "auto"
precision = "float64"
[material]
stiffness = 500.0
damping = {damping}
particle_mass = 0.01
[[bodies]]
block = [{n}, {n}, {nz}]
size = 0.4
neighbours = 26
offset = [0.0, {y}, 0.0]
[effects]
gravity = [0.0, {g}, 0.0]
spring_damping = {spring_damping}
{extra}
"""
FLOOR = "[effects.floor]\nheight = 0.0\nfriction = 0.5\nrestitution = 0.0\n"
VOLUME = "[effects.volume]\nstiffness = 0.0\n"


def block(tmp_path, integrator, *, volume=True, y=1.0, g=0.0, floor=False, n=5, nz=None,
          damping=0.5):  # fmt: skip
    extra = (FLOOR if floor else "") + (VOLUME if volume else "")
    text = SCENE.format(
        integrator=integrator, y=y, g=g, extra=extra, n=n, nz=nz or n, damping=damping,
        spring_damping="true" if damping > 0 else "false",
    )  # fmt: skip
    path = tmp_path / "scene.toml"
    path.write_text(text)
    return Simulator(load_scene(path))


def shape_error(sim) -> float:
    alive = np.asarray(sim.alive)
    x = np.asarray(sim.positions, np.float64)[alive]
    rest = np.asarray(sim.model.rest_positions, np.float64)[alive]
    xc, rc = x - x.mean(0), rest - rest.mean(0)
    u, _, vt = np.linalg.svd(rc.T @ xc)
    d = np.sign(np.linalg.det(u @ vt))
    rot = (u @ np.diag([1.0, 1.0, d]) @ vt).T  # proper: never a reflection
    return float(np.linalg.norm(xc - rc @ rot.T, axis=1).max()) / SIZE


def poke_corner(sim, force=1000.0):
    """1000 N for 50 ms on the corner particle, towards the body's centre (no torque: a spinning
    body would stretch by its centrifugal load, not by a failure to recover)."""
    alive = np.asarray(sim.alive)
    rest = np.asarray(sim.model.rest_positions)
    corner = int(np.argmin(np.where(alive, rest.sum(axis=1), np.inf)))
    d = rest[alive].mean(axis=0) - rest[corner]
    sim.set_local_force([corner], force * d / np.linalg.norm(d))
    sim.step(5)  # 50 ms
    sim.clear_local_force()


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_a_corner_driven_through_the_body_comes_back(tmp_path, integrator):
    for volume, bound in ((False, None), (True, 0.02)):
        sim = block(tmp_path, integrator, volume=volume)
        poke_corner(sim)
        sim.step(295)  # 3 s in all
        assert not sim.paused
        err = shape_error(sim)
        if volume:
            assert err <= bound, err
        else:  # the springs alone keep it tangled: the test can tell the term works
            assert err > 0.1, err


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_a_hard_drop_onto_the_floor_does_not_fold_the_block(tmp_path, integrator):
    sim = block(tmp_path, integrator, y=5.0, g=-50.0, floor=True)
    sim.step(400)  # 4 s, a 22 m/s impact
    assert not sim.paused
    assert shape_error(sim) <= 0.02


@pytest.mark.parametrize("integrator", INTEGRATORS)
@pytest.mark.parametrize("how", ["crushed", "mirrored"])
def test_a_crushed_or_mirrored_block_springs_back(tmp_path, integrator, how):
    sim = block(tmp_path, integrator)
    x = np.asarray(sim.model.rest_positions, np.float64).copy()
    centre = x[:, 1].mean()
    # crushed flat onto a plane (a hair's jitter so that no cell is exactly degenerate), or
    # mirrored through it (every cell inverted)
    rng = np.random.default_rng(1)
    x[:, 1] = centre + (1e-4 * rng.standard_normal(len(x)) if how == "crushed"
                        else centre - x[:, 1])  # fmt: skip
    sim.set_state(positions=x, velocities=np.zeros_like(x))
    sim.step(300)
    assert not sim.paused
    assert shape_error(sim) <= 0.02


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_a_mirrored_block_comes_back_from_nearby_starts_too(tmp_path, integrator):
    """One start can recover by round-off luck (a different spring order flips the stiff
    one-step case below: ``scripts/probe_recovery.py``), so at the default kappa and substeps
    the mirrored block must come back from perturbed starts as well (measured: 0 of 19-25
    starts tangled per integrator, noise 1e-7 .. 1e-3 m)."""
    for seed, noise in ((1, 1e-7), (2, 1e-4), (3, 1e-3)):
        sim = block(tmp_path, integrator)
        x = np.asarray(sim.model.rest_positions, np.float64).copy()
        x[:, 1] = 2 * x[:, 1].mean() - x[:, 1]  # every cell inverted
        x += np.random.default_rng(seed).normal(0.0, noise, x.shape)
        sim.set_state(positions=x, velocities=np.zeros_like(x))
        sim.step(300)
        assert not sim.paused
        assert shape_error(sim) <= 0.02, (seed, noise)


@pytest.mark.parametrize("integrator", ["semi-implicit-euler", "rk4"])
def test_a_cut_body_and_a_sheet_come_back(tmp_path, integrator):
    sim = block(tmp_path, integrator)
    rest = np.asarray(sim.model.rest_positions)
    sim.cut(np.flatnonzero(rest[:, 0] > rest[:, 0].max() - 1e-9))  # one face layer off
    poke_corner(sim)
    sim.step(295)
    assert shape_error(sim) <= 0.02
    # a one-cell-thick sheet, mirrored through its mid-plane (every cell inverted), and dropped
    sheet = block(tmp_path, integrator, nz=2)
    x = np.asarray(sheet.model.rest_positions, np.float64).copy()
    mid = x[:, 2].mean()
    x[:, 2] = 2 * mid - x[:, 2]
    sheet.set_state(positions=x, velocities=np.zeros_like(x))
    sheet.step(300)
    assert not sheet.paused
    assert shape_error(sheet) <= 0.02
    dropped = block(tmp_path, integrator, nz=2, y=5.0, g=-50.0, floor=True)
    dropped.step(400)
    assert shape_error(dropped) <= 0.02


@pytest.mark.parametrize("integrator", ["semi-implicit-euler", "verlet", "rk4"])
def test_energy_rule_and_momentum_with_the_term_on(tmp_path, integrator):
    """A free, undamped, strongly strained body with random velocities: the volume term is
    conservative and exerts no net force or torque. At 80 substeps (h omega_max ~ 0.15) the
    explicit integrators' energy oscillates by O((h omega)^2 / 4) < 1 %; linear momentum is a
    linear invariant of every scheme (exact to round-off); angular momentum is exact for
    semi-implicit Euler with torque-free forces."""
    sim = block(tmp_path, integrator, damping=0.0)
    sim.set_params(substeps=80, verlet_friction=0.0)
    rng = np.random.default_rng(7)
    x = np.asarray(sim.model.rest_positions, np.float64)
    x = x + 0.01 * rng.standard_normal(x.shape)
    v = 0.3 * rng.standard_normal(x.shape)
    v -= v.mean(axis=0)
    sim.set_state(positions=x, velocities=v)
    m = sim.params.particle_mass

    def momenta():
        xs = np.asarray(sim.positions, np.float64)
        vs = np.asarray(sim.velocities, np.float64)
        return m * vs.sum(axis=0), m * np.cross(xs, vs).sum(axis=0)

    e0 = sim.energy()
    assert e0["volume"] > 0.01 * e0["total"]  # the jitter strains the cells: the term is on
    p0, l0 = momenta()
    energies = []
    for _ in range(100):
        sim.step()
        energies.append(sim.energy()["total"])
    p1, l1 = momenta()
    scale = m * np.abs(v).sum()
    assert np.abs(p1 - p0).max() <= 1e-9 * scale
    if integrator == "semi-implicit-euler":
        assert np.abs(l1 - l0).max() <= 1e-9 * scale * SIZE
    assert max(energies) <= e0["total"] * 1.03, (max(energies), e0["total"])


def test_the_term_is_zero_at_rest_and_gives_the_cell_gradient(tmp_path):
    """Forces are the exact negative gradient of the energy (finite differences)."""
    sim = block(tmp_path, "semi-implicit-euler", n=2)
    term = build_volume_term(sim.model, 0.0, sim.params.stiffness)
    rest = np.ascontiguousarray(np.asarray(sim.model.rest_positions, np.float64).T)
    assert term.energy(rest) == 0.0
    rng = np.random.default_rng(3)
    x = rest + 0.02 * rng.standard_normal(rest.shape)
    f = term.forces(x)
    eps = 1e-6
    for p in range(8):
        for a in range(3):
            xp, xm = x.copy(), x.copy()
            xp[a, p] += eps
            xm[a, p] -= eps
            grad = (term.energy(xp) - term.energy(xm)) / (2 * eps)
            assert f[a, p] == pytest.approx(-grad, rel=1e-5, abs=1e-9)
    assert VOLUME_ALPHA > 0


def direct_forces(term, x):
    """``(P, 3)``: each particle's sum over its live cells of ``-kappa V0 (J - 1) cof(F) D_m^-T
    s_k`` with ``F = D_s D_m^-1``, in float64 numpy (``x (P, 3)``)."""
    cells, live = term.cells, term.live
    S, Minv = term.signs.astype(np.float64), term.Minv.astype(np.float64)
    F = np.einsum("cia,ib,cbd->cad", x[cells[live]], S, Minv[live])
    cof = np.linalg.det(F)[:, None, None] * np.linalg.inv(F).transpose(0, 2, 1)
    G = (
        (term.coef[live] * (np.linalg.det(F) - 1))[:, None, None]
        * cof
        @ Minv[live].transpose(0, 2, 1)
    )
    want = np.zeros((x.shape[0], 3))
    np.add.at(want, cells[live].reshape(-1), -np.einsum("cab,kb->cka", G, S).reshape(-1, 3))
    return want


def test_the_compiled_forces_hold_for_any_rest_shape(tmp_path):
    """The compiled cell pass uses ``cof(D_s) / det D_m`` for ``cof(F) D_m^-T`` (``D_m^-1``
    drops out): exact for any rest cell, not only axis-aligned cubes. A block whose rest shape
    is rotated, sheared, stretched and mirrored (``det < 0``: its cells' corner order is
    reversed) gets the forces of the ``D_m^-1`` formula."""
    import dataclasses

    sim = block(tmp_path, "semi-implicit-euler", n=4)
    rng = np.random.default_rng(11)
    A = np.linalg.qr(rng.standard_normal((3, 3)))[0] @ np.array(
        [[1.3, 0.4, -0.2], [0.0, 0.7, 0.3], [0.0, 0.0, -1.1]]
    )
    rest = np.asarray(sim.model.rest_positions, np.float64) @ A.T + [0.5, 2.0, -1.0]
    assert np.linalg.det(A) < 0
    model = dataclasses.replace(sim.model, rest_positions=rest)
    term = build_volume_term(model, 0.0, sim.params.stiffness)
    x = rest + 0.03 * rng.standard_normal(rest.shape)
    want = direct_forces(term, x)
    got = term.forces(np.ascontiguousarray(x.T))
    np.testing.assert_allclose(got.T, want, rtol=0, atol=1e-10 * np.abs(want).max())
    assert np.abs(want).max() > 0


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_the_compiled_forces_match_a_direct_sum_on_a_cut_mesh(precision):
    """The compiled passes (cell runs, gather segments at constant column offsets) give each
    particle the sum over its cells of ``-kappa V0 (J - 1) cof(F) D_m^-T s_k``, computed here
    directly with numpy, on a carved mesh lattice (irregular rows) with a cut through it, in
    both passes (serial and parallel) and inside the fused explicit step (a substep from rest
    with and without the term differs by ``h f / m``)."""
    from softbody_server.scene import default_scene

    scene = default_scene("bunny", resolution=16).with_changes(
        precision=precision, integrator="semi-implicit-euler"
    )
    sim = Simulator(scene)
    P = sim.model.particle_count
    sim.cut(np.arange(P // 3, P // 3 + 40))
    term = build_volume_term(sim.model, 0.0, sim.params.stiffness)
    rest = np.asarray(sim.model.rest_positions, np.float64)
    x = rest + 0.01 * np.random.default_rng(5).standard_normal(rest.shape)
    want = direct_forces(term, x)
    xs = np.ascontiguousarray(x.T, term.total.dtype)
    zero = np.zeros_like(term.total)
    tol = dict(rtol=0, atol=(1e-4 if precision == "float32" else 1e-10) * np.abs(want).max())
    for parallel in (False, True):
        got = term.with_external(xs, None, zero, parallel)
        np.testing.assert_allclose(got.T, want, **tol)
    assert term.gseg.shape[0] > term.gptr.shape[0] - 1  # the mesh needs several segments
    # the fused step: one semi-implicit Euler substep from rest, with and without the term
    h = 1e-4
    dv = []
    for on in (True, False):
        sim.set_volume(on)
        sim.set_state(positions=x, velocities=np.zeros_like(x))
        sim.substep(h)
        dv.append(np.array(sim.velocities, np.float64))
    force = (dv[0] - dv[1]) * sim.params.particle_mass / h
    np.testing.assert_allclose(force, want, rtol=0, atol=10 * tol["atol"])


@pytest.mark.parametrize("scheme", ["semi-implicit-euler", "verlet"])
def test_the_in_order_step_gives_the_parallel_steps_bits(scheme):
    """On one thread the fused step walks its blocks in order and each block computes its own
    cells just before it gathers (``order``); on more threads every cell is computed first.
    Both give the same bits (the same arithmetic, only a different schedule), on a carved
    mesh with a cut (several runs, gather segments, pieces cut at block boundaries), so the
    tuner's thread choice never changes a result."""
    import numba

    from softbody_server.scene import default_scene

    scene = default_scene("bunny", resolution=24).with_changes(integrator=scheme)
    sim = Simulator(scene)
    P = sim.model.particle_count
    sim.cut(np.arange(P // 3, P // 3 + 60))
    rest = np.asarray(sim.model.rest_positions, np.float64)
    sim.set_state(positions=rest + 0.01 * np.random.default_rng(3).standard_normal(rest.shape))
    sim.step()
    a, m, s = sim._arrays, sim.model, sim.state
    assert a.parallel and a.volume.cptr is not None
    ker, va, one = sim.solver._kernels(a, a.effects)
    assert one is not None and not np.array_equal(va[0], one[1][0])  # rows against pieces
    out = []
    for k, v in ((ker, va), one):
        X, V, Xp = s.x.copy(), s.v.copy(), s.x_prev.copy()
        Xo, Vo, Xpo = np.zeros_like(X), np.zeros_like(V), np.zeros_like(Xp)
        with numba.parallel_chunksize(4):
            k(X, V, Xp, *m.topology, m.frozen, s.f_ext, a.c, a.scratch, Xo, Vo, Xpo, 3, *v)
        out.append((Xo, Vo, Xpo))
    for got, want in zip(out[1], out[0], strict=True):
        assert np.array_equal(got, want)
    assert np.abs(out[0][1]).max() > 0


def test_without_the_section_there_is_no_term(tmp_path):
    sim = block(tmp_path, "semi-implicit-euler", volume=False)
    assert not sim.volume_enabled and sim.energy()["volume"] == 0.0
    sim.set_volume(True)
    assert sim.volume_enabled


@pytest.mark.parametrize("integrator", ["implicit-euler", "vbd"])
def test_energy_rule_and_momentum_with_the_term_in_the_solve(tmp_path, integrator):
    """The implicit solvers carry the term inside their solve: on a free, undamped, strained
    body with random velocities they only dissipate (backward Euler), and the rigid fit of a
    body touching nothing keeps its momentum to round-off. That round-off is a random walk over
    the 8000 substeps (one fit each; measured 3e-10 of ``scale`` before the term entered the
    implicit solve, 9e-10 after; vbd 1e-10), so the bound is 1e-8 of ``scale`` here."""
    sim = block(tmp_path, integrator, damping=0.0)
    sim.set_params(substeps=80)
    rng = np.random.default_rng(7)
    x = np.asarray(sim.model.rest_positions, np.float64)
    x = x + 0.01 * rng.standard_normal(x.shape)
    v = 0.3 * rng.standard_normal(x.shape)
    v -= v.mean(axis=0)
    sim.set_state(positions=x, velocities=v)
    m = sim.params.particle_mass
    e0 = sim.energy()
    assert e0["volume"] > 0.01 * e0["total"]
    p0 = m * v.sum(axis=0)
    for _ in range(100):
        sim.step()
        assert sim.energy()["total"] <= e0["total"] * (1 + 1e-9)
    p1 = m * np.asarray(sim.velocities, np.float64).sum(axis=0)
    assert np.abs(p1 - p0).max() <= 1e-8 * m * np.abs(v).sum()


@pytest.mark.parametrize("integrator", ["implicit-euler", "vbd"])
def test_a_stiff_volume_term_is_treated_implicitly(tmp_path, integrator):
    """kappa = 1e5 Pa (10x the default 2 k / a) on the mirrored block, dt = 10 ms, one
    substep. With the term as an explicit force (before it entered the solves) implicit-euler
    tripped the watchdog on the first frame and vbd on the third (energy 4.7e23 J from 1.3e4 J;
    at the default kappa vbd's energy rose 20 % above its start). With its force and
    Gauss-Newton Hessian in the solve both recover, and the energy never exceeds its start.
    Known weakness (issue 12): for implicit-euler this exact start's recovery is decided by
    round-off; perturbed starts (noise 1e-7 .. 1e-3 m) end tangled in 20 of 81
    (``scripts/probe_recovery.py``), in an hourglass tangle (an edge row folded back) that the
    cells' centre J does not see. It is a local minimum of this energy, not only of the one big
    step: semi-implicit-euler at its own substeps also ends there from 2 of 11 starts at 1e-7.
    The Newton line search leaves the count about as it was (22 of 81 without it); a hourglass
    stiffness of 0.25 kappa a removed it in a numpy trial (0 of 81; 0.1 kappa a: 10 of 31)."""
    sim = block(tmp_path, integrator)
    sim.set_params(substeps=1, volume_stiffness=1e5)
    x = np.asarray(sim.model.rest_positions, np.float64).copy()
    centre = x[:, 1].mean()
    x[:, 1] = 2 * centre - x[:, 1]  # every cell inverted
    sim.set_state(positions=x, velocities=np.zeros_like(x))
    e0 = sim.energy()["total"]
    assert e0 > 1e3  # the inverted cells hold the energy (kappa V0 / 2 per cell)
    for _ in range(300):
        sim.step()
        assert not sim.paused
        assert sim.energy()["total"] <= e0 * (1 + 1e-9)
    assert shape_error(sim) <= 0.02


def _mirrored(tmp_path, kappa):
    """The mirrored block (every cell inverted) at rest, implicit-euler, ``kappa`` (0: default)."""
    sim = block(tmp_path, "implicit-euler")
    if kappa:
        sim.set_params(substeps=1, volume_stiffness=kappa)
    x = np.asarray(sim.model.rest_positions, np.float64).copy()
    x[:, 1] = 2 * x[:, 1].mean() - x[:, 1]
    sim.set_state(positions=x, velocities=np.zeros_like(x))
    return sim


@pytest.mark.parametrize("kappa", [0.0, 1e5])
def test_the_slot_table_pcg_solves_the_same_system_with_the_term(tmp_path, kappa):
    """Both variants of the slot-table PCG (``be_solver``: the spring axes from both ends, the
    term in two gathered passes) and the serial per-spring PCG solve one system: a step of the
    mirrored block two frames into its recovery, random velocities and forces, solved to
    rtol = 1e-12, give the same velocity change to 1e-9 of its size."""
    from softbody_server.physics.solvers.implicit_euler import kernels as be
    from softbody_server.physics.volume import volume_jacobians

    sim = _mirrored(tmp_path, kappa)
    sim.step(2)
    ie, a, m = sim.solver, sim._arrays, sim.model
    x64, v64, f64, *_, free = ie.work
    rng = np.random.default_rng(3)
    V = v64 + 0.1 * rng.standard_normal(v64.shape)
    F = f64 + 0.1 * rng.standard_normal(f64.shape)
    vol = a.volume
    vt, jac = ie._volume_tables(vol)
    assert vt[0].shape[0] == 64 and vt[3] is not None
    k, b, mass, h, drag = float(a.c[0]), 0.5, 0.01, 0.01, 0.0
    volume_jacobians(x64, vol.cells, vol.live, *jac[:3], h * h, vt[1], vt[2], jac[3])
    assert np.abs(vt[1]).max() > 0 and vt[2].min() > 0
    topo = (m.slot_neighbour, m.slot_rest.astype(np.float64),
            m.slot_rest_table.astype(np.float64), m.slot_stiffness_table.astype(np.float64),
            not m.uniform)  # fmt: skip
    common = (free, k, b, mass, h, drag, 1e-12, 5000)
    out = []
    for parallel in (False, True):
        w = [np.zeros_like(x64) for _ in range(6)]
        be.be_solver(parallel)(x64, V, F, *topo, *common, *w, *vt, *ie.contacts.args)
        out.append(w[0])
    S = m.spring_count
    w = [np.zeros_like(x64) for _ in range(6)] + [np.zeros((S, 3)), np.zeros(S), np.zeros(S)]
    be.be_solve_springs(x64, V, F, m.springs, m.rest_length, m.stiffness_scale, *common, *w,
                        *vt[:3], *ie.contacts.args)  # fmt: skip
    scale = np.abs(w[0]).max()
    assert scale > 0
    for dv in out:
        assert np.abs(dv - w[0]).max() <= 1e-9 * scale
    # without the term's passes the slot-table solve is a different system
    w = [np.zeros_like(x64) for _ in range(6)]
    be.be_solver(False)(x64, V, F, *topo, *common, *w, *ie._volume_tables(None)[0],
                        *ie.contacts.args)  # fmt: skip
    assert np.abs(w[0] - out[0]).max() > 1e-3 * scale


def _free_strained(tmp_path, kappa):
    """The free, undamped, strained block with random velocities, implicit-euler."""
    sim = block(tmp_path, "implicit-euler", damping=0.0)
    sim.set_params(volume_stiffness=kappa)
    rng = np.random.default_rng(7)
    x = np.asarray(sim.model.rest_positions, np.float64)
    x = x + 0.01 * rng.standard_normal(x.shape)
    v = 0.3 * rng.standard_normal(x.shape)
    sim.set_state(positions=x, velocities=v - v.mean(axis=0))
    return sim


@pytest.mark.parametrize("kappa", [0.0, 1e5])
def test_the_parallel_pcg_with_the_term_follows_the_serial_one(tmp_path, monkeypatch, kappa):
    """With ``[effects.volume]`` the dispatch takes the parallel slot-table PCG on many threads
    (forced here): on the free strained block its trajectory over 50 frames stays within
    ``rtol`` of the path's length of the serial PCG's (each solve is within ``rtol`` of the
    exact one; measured 2e-13 .. 1e-10 m), and the energy never rises above its start. Then
    the stiff mirrored block (kappa = 1e5, one substep) keeps the energy rule on that path."""
    from softbody_server.physics.solvers.implicit_euler import kernels as be
    from softbody_server.physics.solvers.implicit_euler import solver

    ref = _free_strained(tmp_path, kappa)
    monkeypatch.setattr(solver, "IMPLICIT_PARALLEL_THREADS", 1)
    sim = _free_strained(tmp_path, kappa)
    sim._arrays.parallel = True
    calls = []
    par = be.be_solver(True)
    monkeypatch.setattr(be, "be_solver", lambda p: calls.append(p) or par)
    rtol = sim._arrays.implicit_rtol
    e0 = sim.energy()["total"]
    path = 0.0
    for _ in range(50):
        monkeypatch.setattr(solver, "IMPLICIT_PARALLEL_THREADS", 8)
        ref.step()
        monkeypatch.setattr(solver, "IMPLICIT_PARALLEL_THREADS", 1)
        x0 = np.asarray(sim.positions, np.float64).copy()
        sim.step()
        x = np.asarray(sim.positions, np.float64)
        path += np.abs(x - x0).max()
        assert sim.energy()["total"] <= e0 * (1 + 1e-9)
        assert np.abs(x - np.asarray(ref.positions, np.float64)).max() <= rtol * path
    assert calls and all(calls) and sim._arrays.volume is not None
    stiff = _mirrored(tmp_path, 1e5)
    stiff._arrays.parallel = True
    e0 = stiff.energy()["total"]
    for _ in range(100):
        stiff.step()
        assert not stiff.paused
        assert stiff.energy()["total"] <= e0 * (1 + 1e-9)
