"""Physics against closed-form results; every tolerance is derived from the step h."""

from __future__ import annotations

import math

import numpy as np
import pytest

from softbody_server.geometry.lattice import block_lattice
from softbody_server.params import Params
from softbody_server.physics import Simulator
from softbody_server.physics.builder import ModelBuilder


def lattice(pos, grid, springs, rest, neighbours=6):
    """A model builder holding these particles and springs (any rest length)."""
    b = ModelBuilder()
    b.add_particles(pos, grid, springs, rest, neighbours=neighbours)
    return b


def simulator(lat, *, k=100.0, b=0.0, m=0.01, gravity=(0, 0, 0), integrator="semi-implicit-euler",
              dt=0.01, substeps=1, precision="float64", friction=0.01, **effects):  # fmt: skip
    """``lat``: a ModelBuilder or a lattice (added to a new builder)."""
    if not isinstance(lat, ModelBuilder):
        builder = ModelBuilder()
        builder.add_lattice(lat)
        lat = builder
    model = lat.finalize(precision)
    params = Params(
        stiffness=k,
        damping=b,
        particle_mass=m,
        gravity=tuple(gravity),
        integrator=integrator,
        dt=dt,
        substeps=substeps,
        verlet_friction=friction,
        implicit_tolerance=1e-10,
        implicit_max_iterations=500,
        neighbours=model.neighbours,
        **effects,
    )
    return Simulator(model=model, params=params)


def two_particles(stretch, L=0.1):
    return lattice([[0, 0, 0], [L + stretch, 0, 0]], [[0, 0, 0], [1, 0, 0]], [[0, 1]], [L])


def spring_extension_series(sim, frames):
    out = np.empty(frames)
    for i in range(frames):
        sim.step()
        out[i] = sim.spring_lengths()[0] - sim.model.rest_length[0]
    return out


def crossings(y, h):
    """Times [s] of upward zero crossings (linear interpolation between samples)."""
    idx = np.nonzero((y[:-1] < 0) & (y[1:] >= 0))[0]
    frac = -y[idx] / (y[idx + 1] - y[idx])
    return (idx + 1 + frac) * h  # sample i is at time (i + 1) h


@pytest.mark.parametrize("integrator", ["semi-implicit-euler", "verlet", "rk4"])
def test_two_particle_period(integrator):
    k, m, h = 100.0, 0.01, 2e-4
    mu = m / 2
    omega = math.sqrt(k / mu)
    period = 2 * math.pi * math.sqrt(mu / k)
    sim = simulator(two_particles(0.01), k=k, m=m, dt=h, integrator=integrator, friction=0.0)
    x = spring_extension_series(sim, int(6 * period / h))
    t = crossings(x, h)
    measured = np.diff(t).mean()
    # discretisation: the period error of these schemes is O((omega h)^2) (Stormer/symplectic
    # Euler: T_h = 2 pi h / acos(1 - (omega h)^2 / 2)); crossing interpolation adds O(h^2 / T)
    tol = (omega * h) ** 2 / 12 * period + 2 * h**2 / period + 1e-12
    assert abs(measured - period) <= tol, (measured, period, tol)


def test_two_particle_damped_decay():
    k, m, b, h = 100.0, 0.01, 0.02, 1e-4
    mu = m / 2
    gamma = b / mu  # relative coordinate: mu x'' = -k x - b x'
    sim = simulator(two_particles(0.01), k=k, b=b, m=m, dt=h)
    n = 4000
    x = spring_extension_series(sim, n)
    v_rel = np.gradient(x, h)
    omega_d = math.sqrt(k / mu - gamma**2 / 4)
    # amplitude from the phase-independent envelope A^2 = x^2 + ((x' + gamma x / 2) / omega_d)^2
    env = np.sqrt(x**2 + ((v_rel + gamma * x / 2) / omega_d) ** 2)
    t = (np.arange(n) + 1) * h
    sl = slice(100, n - 100)
    rate = -np.polyfit(t[sl], np.log(env[sl]), 1)[0]
    # discrete semi-implicit Euler: |lambda|^2 = 1 - h gamma exactly, so its decay rate is
    # -log(1 - h gamma) / (2 h) = gamma/2 (1 + h gamma / 2 + ...); np.gradient adds O((omega h)^2)
    expected = gamma / 2
    tol = expected * (h * gamma / 2 + (omega_d * h) ** 2 + 1e-3)
    assert abs(rate - expected) <= tol, (rate, expected, tol)


def free_particle():
    return lattice([[0, 1.0, 0]], [[0, 0, 0]], np.zeros((0, 2)), [])


@pytest.mark.parametrize(
    "integrator", ["semi-implicit-euler", "verlet", "rk4", "implicit-euler", "vbd"]
)
def test_free_fall_matches_discrete_solution(integrator):
    g, h, n = -9.81, 0.01, 50
    sim = simulator(free_particle(), gravity=(0, g, 0), dt=h, integrator=integrator, friction=0.0)
    v0 = 0.3
    sim.set_state(velocities=[[0, v0, 0]])
    ys = []
    for _ in range(n):
        sim.step()
        ys.append(float(sim.positions[0, 1]))
    steps = np.arange(1, n + 1)
    if integrator in ("semi-implicit-euler", "implicit-euler", "vbd"):
        # v_n = v0 + n h g, y_n = y0 + h sum_{i<=n} v_i
        exact = 1.0 + steps * h * v0 + h * h * g * steps * (steps + 1) / 2
    elif integrator == "verlet":
        # y_{n+1} = 2 y_n - y_{n-1} + g h^2 with y_{-1} = y0 - h v0
        y_prev, y, exact = 1.0 - h * v0, 1.0, []
        for _ in range(n):
            y, y_prev = 2 * y - y_prev + g * h * h, y
            exact.append(y)
        exact = np.array(exact)
    else:  # rk4 is exact for constant acceleration
        t = steps * h
        exact = 1.0 + v0 * t + 0.5 * g * t * t
    np.testing.assert_allclose(ys, exact, rtol=0, atol=1e-12)


def test_hanging_column_static_stretch():
    n, L, k, m, g = 6, 0.1, 200.0, 0.01, 9.81
    grid = [[0, i, 0] for i in range(n)]
    pos = [[0, i * L, 0] for i in range(n)]
    springs = [[i, i + 1] for i in range(n - 1)]
    lat = lattice(pos, grid, springs, [L] * (n - 1))
    lat.pin([n - 1])
    sim = simulator(lat, k=k, b=0.5, m=m, gravity=(0, -g, 0), dt=0.01, substeps="auto",
                    drag=0.05)  # fmt: skip
    for _ in range(400):
        sim.step()
    assert sim.max_speed() < 1e-9
    ext = sim.spring_lengths() - L
    # spring i (from the bottom) carries the weight of the i + 1 particles below it
    expected = (np.arange(n - 1) + 1) * m * g / k
    np.testing.assert_allclose(ext, expected, rtol=1e-6)


def test_undamped_euler_energy_bounded():
    lat = block_lattice(3, spacing=0.1, neighbours=26)
    k, m = 100.0, 0.01
    sim = simulator(lat, k=k, m=m, dt=0.001, substeps=1)
    rng = np.random.default_rng(1)
    sim.set_state(positions=lat.particle_pos + rng.normal(0, 0.005, lat.particle_pos.shape))
    h = 0.001
    omega_max = math.sqrt(2 * k * 26 / m)  # Gershgorin bound used by "auto" substeps
    assert h * omega_max < 2 * 0.9
    e0 = sim.energy()["total"]
    energies = []
    for _ in range(10_000):
        sim.step()
        energies.append(sim.energy()["total"])
    energies = np.array(energies)
    # symplectic Euler conserves a shadow energy within O(h omega); no secular drift
    assert np.all(np.abs(energies - e0) <= h * omega_max * e0)
    drift = abs(energies[-1000:].mean() - energies[:1000].mean())
    assert drift <= 0.05 * h * omega_max * e0


def test_integrators_agree_with_rk4():
    lat = block_lattice(3, spacing=0.1, neighbours=18)
    rng = np.random.default_rng(2)
    start = lat.particle_pos + rng.normal(0, 0.004, lat.particle_pos.shape)
    T = 0.1

    def run(integrator, h):
        sim = simulator(lat, k=50.0, b=0.02, m=0.01, gravity=(0, -9.81, 0), dt=h,
                        integrator=integrator, friction=0.0)  # fmt: skip
        sim.set_state(positions=start)
        a_max = 0.0
        for _ in range(round(T / h)):
            v = np.array(sim.velocities)
            sim.step()
            a_max = max(a_max, np.abs(np.array(sim.velocities) - v).max() / h)
        return np.array(sim.positions, dtype=float), a_max

    ref, a_max = run("rk4", 1e-4)
    for integ in ("semi-implicit-euler", "verlet", "implicit-euler", "vbd"):
        e1 = np.abs(run(integ, 4e-4)[0] - ref).max()
        e2 = np.abs(run(integ, 2e-4)[0] - ref).max()
        # first order (Verlet second): halving h must at least halve the error (+ slack), and
        # the global error of a first-order method is at most about (h / 2) T max|x''|
        assert e2 <= 0.6 * e1 + 1e-12, (integ, e1, e2)
        assert e1 <= 0.5 * 4e-4 * T * a_max, (integ, e1, a_max)
