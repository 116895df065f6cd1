"""The studies: their references are right, and the quick study (what CI runs) works end to end."""

from __future__ import annotations

import csv
import math
import time

import numpy as np
import pytest

from softbody_server.cli import main
from softbody_server.geometry.lattice import block_lattice
from softbody_server.study import cases, reference, stability, theory


def test_two_particle_closed_form_solves_the_ode():
    """r'' = -(k/mu)(r - l0) - (b/mu) r' holds for the closed form (finite differences)."""
    m, k, b, l0, a = 0.01, 20.0, 0.01, 0.1, 0.01
    h = 1e-5
    t = np.arange(0, 0.3, h)
    r = theory.two_particle_motion(t, mass=m, stiffness=k, damping=b, rest_length=l0, stretch=a)
    mu = m / 2
    acc = (r[2:] - 2 * r[1:-1] + r[:-2]) / h**2
    vel = (r[2:] - r[:-2]) / (2 * h)
    resid = acc + (k / mu) * (r[1:-1] - l0) + (b / mu) * vel
    assert np.abs(resid).max() < 1e-4 * (k / mu) * a
    assert r[0] == pytest.approx(l0 + a)
    period = theory.two_particle_period(mass=m, stiffness=k, damping=b)
    assert theory.measured_period(t, r - l0) == pytest.approx(period, rel=1e-4)


def test_lattice_moduli_match_the_cauchy_solid():
    # 26 neighbours, uniform k: C11 = 13k/3h, C12 = 7k/3h -> E = 2.7 k/h, nu = 0.35
    mod = theory.lattice_moduli(0.1, (1.0, 1.0, 1.0))
    assert mod["young"] == pytest.approx(27.0)
    assert mod["poisson"] == pytest.approx(0.35)
    assert theory.lattice_moduli(1.0, (1.0, 1.0, 0.0))["poisson"] == pytest.approx(0.25)


def test_omega_max_and_bounds_of_one_spring():
    lat = block_lattice((2, 1, 1), spacing=0.1, neighbours=6)
    w = theory.omega_max(lat.particle_pos, lat.springs, lat.rest_length, np.array([50.0]), 0.01)
    assert w == pytest.approx(math.sqrt(2 * 50.0 / 0.01))  # relative mode, mu = m/2
    assert theory.stability_bound("semi-implicit-euler", w) == pytest.approx(2 / w)
    assert theory.stability_bound("rk4", w) == pytest.approx(2 * math.sqrt(2) / w)
    assert theory.stability_bound("implicit-euler", w) == math.inf


def test_static_equilibrium_of_a_hanging_column():
    """A vertical chain pinned at the top: spring i carries the weight of everything below it."""
    n, k, m, g = 6, 200.0, 0.05, 9.81
    lat = block_lattice((1, n, 1), spacing=0.1, neighbours=6)
    rest = lat.particle_pos
    pinned = rest[:, 1] == rest[:, 1].max()
    x = theory.static_equilibrium(
        rest, lat.springs, lat.rest_length, np.full(len(lat.springs), k),
        np.full(n, m), (0, -g, 0), pinned,
    )  # fmt: skip
    order = np.argsort(-rest[:, 1])  # top first
    ext = -np.diff(x[order, 1]) - 0.1
    below = np.arange(n - 1, 0, -1)  # particles hanging from spring i
    np.testing.assert_allclose(ext, below * m * g / k, rtol=1e-8)


def test_compiled_reference_takes_the_simulators_rk4_steps():
    """The study's fast reference loop and Simulator(rk4) take the same steps (floor + poke)."""
    case = cases.bunny_case("medium", seconds=0.6)
    a = case.simulator("rk4", 0.01, 32)
    b = case.simulator("rk4", 0.01, 32)
    for _ in range(55):  # through the landing and into the poke (0.5 s)
        reference.rk4_frame(a, 32)
        b.step()
    assert not b.paused and np.isfinite(a.state.x).all()
    assert a.time == pytest.approx(b.time)
    # bit-identical today; a tolerance far below any integrator error keeps the contract
    # (same method, same forces) without tying it to the kernels' floating-point order
    np.testing.assert_allclose(a.state.x, b.state.x, rtol=0, atol=1e-10)
    np.testing.assert_allclose(a.state.v, b.state.v, rtol=0, atol=1e-8)


def test_cantilever_static_sag_converges_towards_beam_theory():
    sags = [cases.cantilever_case(n).extra["sag_static"] for n in (1, 2, 3)]
    beam = cases.cantilever_case(1).extra["sag_beam"]
    assert sags[0] < sags[1] < sags[2] < beam  # coarse lattices are stiff; refining softens
    assert sags[2] - sags[1] < sags[1] - sags[0]  # and the refinements' increments shrink


def test_bisection_finds_the_theoretical_explicit_limit():
    from softbody_server.physics.simulator import AUTO_SAFETY

    for integ, nb in (("semi-implicit-euler", 26), ("semi-implicit-euler", 6), ("rk4", 18)):
        r = stability.largest_stable_step(integ, nb, steps=200, iterations=7, n=4)
        # 7 halvings of [0.5, 1.5] x bound leave a bracket of 1/128 of the bound; the 6-neighbour
        # block has zero-stiffness shear modes whose slow drift the bisection partly counts
        assert r["measured_over_bound"] == pytest.approx(1.0, abs=0.06 if nb == 6 else 0.03), r
        # the step "auto" substeps take stays on the safe side of what was measured
        assert AUTO_SAFETY * r["auto_estimate_ms"] < r["measured_ms"], r


def test_vbd_is_stable_up_to_the_frame_cap_far_beyond_the_explicit_limit():
    """Backward Euler by VBD on the perturbed block: every step of the ladder up to the 10 ms
    cap stays bounded, for the soft block and for k = 1e6 N/m with 1 g particles."""
    for k, mass in ((1.0e3, 1.0e-2), (1.0e6, 1.0e-3)):
        r = stability.implicit_ladder("vbd", 26, stiffness=k, mass=mass, steps=200, n=4)
        assert r["measured_ms"] == pytest.approx(10.0), r
        assert r["measured_over_bound"] > (4.0 if k < 1e4 else 500.0), r


def test_quick_study_via_the_cli(tmp_path):
    """``softbody study accuracy --quick`` (CI): files written, unstable runs kept, sane errors."""
    t0 = time.perf_counter()
    assert main(["study", "accuracy", "--quick", "--out", str(tmp_path), "--no-progress"]) == 0
    elapsed = time.perf_counter() - t0
    for name in ("accuracy.csv", "accuracy.png", "accuracy.md", "cantilever_grid.csv",
                 "cantilever_grid.png"):  # fmt: skip
        assert (tmp_path / name).stat().st_size > 0, name
    rows = list(csv.DictReader((tmp_path / "accuracy.csv").open()))
    assert {r["integrator"] for r in rows} == {
        "semi-implicit-euler", "verlet", "rk4", "implicit-euler", "vbd"
    }  # fmt: skip
    assert {r["case"] for r in rows} == {"spring", "cantilever", "bunny-medium"}
    # unstable runs are reported, not dropped: the cantilever's explicit 10 ms single step
    bad = [r for r in rows if r["stable"] == "False"]
    assert any(r["case"] == "cantilever" and r["dt_ms"] == "10" for r in bad)
    assert all(r["integrator"] not in ("implicit-euler", "vbd") for r in bad)
    # every explicit run with automatic substeps is stable (the guard works)
    auto = [r for r in rows if r["substeps_option"] == "auto"]
    assert auto and all(r["stable"] == "True" for r in auto)
    # spring, closed form: semi-implicit Euler's period error is O((omega h)^2)
    spring = {(r["integrator"], r["dt_ms"]): r for r in rows if r["case"] == "spring"}
    omega_h = 2 * math.pi / 0.1 * 0.5e-3
    assert float(spring["semi-implicit-euler", "0.5"]["period_error"]) < omega_h**2
    assert float(spring["rk4", "0.5"]["position_error"]) < 1e-6
    # the reference is rk4 at h/64: rk4 at the finest step is close to it
    fine = [r for r in rows if r["integrator"] == "rk4" and r["dt_ms"] == "0.5"
            and r["substeps_option"] == "1" and r["case"] != "spring"]  # fmt: skip
    tol = {"cantilever": 1e-4, "bunny-medium": 0.05}  # floor contact + friction: first order
    assert fine and all(float(r["position_error"]) < tol[r["case"]] for r in fine), fine
    # no stable explicit run creates energy (the implicit one with floor contact: see
    # tests/test_hard_cases.py, where that is checked case by case)
    for r in rows:
        if r["stable"] == "True" and r["case"] != "spring" and r["integrator"] != "implicit-euler":
            assert float(r["energy_gain"]) < 0.01, r
    for r in rows:
        if r["case"] == "cantilever":
            assert float(r["energy_gain"]) < 0.01 or r["stable"] == "False", r
    grid = list(csv.DictReader((tmp_path / "cantilever_grid.csv").open()))
    for r in grid:
        assert float(r["sag_simulated"]) == pytest.approx(float(r["sag_static"]), rel=0.02)
    assert elapsed < 120, f"the quick study took {elapsed:.0f} s (budget 60 s on a free machine)"


def test_study_cli_refuses_bad_options(tmp_path, capsys):
    assert main(["study", "accuracy", "--threads", "0", "--out", str(tmp_path)]) == 2
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["study", "stability", "--out", str(f)]) == 2
    err = capsys.readouterr().err
    assert "--threads" in err and "not a folder" in err and "Traceback" not in err
