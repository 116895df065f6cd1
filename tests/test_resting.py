"""A body resting on the floor comes to rest, for every integrator (issue 12).

The 5×5×5 block of the issue (26 neighbours, 0.4 m, k = 500 N/m, b = 0.5 N s/m, 10 g particles)
stands on the floor under gravity. Every integrator must bring it to rest (kinetic energy below
1e-8 J after 4 s) with its centre of mass inside the range of static equilibria: between the
frictionless one (bottom layer free to spread along the floor: the lowest) and the fully stuck one
(bottom layer held where it stands: the highest). rk4 used to keep a bottom-layer velocity of
-1.74 mm/s for ever (KE 2.4e-7 J) with its centre of mass 34 µm below the frictionless
equilibrium, because its floor was a projection after the whole step.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from softbody_server.params import INTEGRATORS
from softbody_server.physics.simulator import Simulator
from softbody_server.runtime.loop import SimulationLoop
from softbody_server.scene import load_scene
from softbody_server.study import theory

SCENE = """
name = "rest"
[simulation]
integrator = "{integrator}"
dt = 0.01
substeps = "auto"
precision = "float64"
[material]
stiffness = 500.0
damping = 0.5
particle_mass = 0.01
[[bodies]]
block = [5, 5, 5]
size = 0.4
neighbours = 26
[effects]
gravity = [0.0, -9.81, 0.0]
spring_damping = true
[effects.floor]
height = 0.0
friction = 0.5
restitution = 0.0
"""
K, M, G = 500.0, 0.01, 9.81


def resting_block(tmp_path, integrator) -> Simulator:
    path = tmp_path / f"rest_{integrator}.toml"
    path.write_text(SCENE.format(integrator=integrator))
    return Simulator(load_scene(path))


def equilibrium_range(sim: Simulator) -> tuple[float, float]:
    """Centre-of-mass heights [m] of the frictionless and the fully stuck static equilibria."""
    rest = np.asarray(sim.model.rest_positions, np.float64)
    springs = np.asarray(sim.model.springs, np.int64)
    rest_length = np.asarray(sim.model.rest_length, np.float64)
    bottom = rest[:, 1] <= rest[:, 1].min() + 1e-12
    # fully stuck: the bottom layer pinned where it stands
    stuck = theory.static_equilibrium(
        rest, springs, rest_length, np.full(len(springs), K), np.full(len(rest), M),
        (0.0, -G, 0.0), bottom, tolerance=1e-12,
    )  # fmt: skip
    # frictionless: the bottom layer's heights fixed, everything else free (one bottom particle
    # fully fixed and one more held in z remove the rigid slides and the spin about y)
    fixed = np.zeros_like(rest, bool)
    fixed[bottom, 1] = True
    b = np.flatnonzero(bottom)
    fixed[b[0], :] = True
    fixed[b[-1], 2] = True
    x = theory.static_equilibrium(
        rest, springs, rest_length, np.full(len(springs), K), np.full(len(rest), M),
        (0.0, -G, 0.0), fixed, tolerance=1e-12,
    )  # fmt: skip
    return float(x[:, 1].mean()), float(stuck[:, 1].mean())


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_a_block_on_the_floor_comes_to_rest_at_a_static_equilibrium(tmp_path, integrator):
    sim = resting_block(tmp_path, integrator)
    lo, hi = equilibrium_range(sim)
    assert hi - lo > 1e-6  # the range is real: friction holds the bottom layer in
    sim.step(400)  # 4 s
    assert not sim.paused
    kinetic = sim.energy()["kinetic"]
    assert kinetic <= 1e-8, kinetic
    com = float(np.asarray(sim.positions)[:, 1].mean())
    # a settled body may sit anywhere between the two; the spring and floor rules are exact at
    # rest, so only the solver's residual (far below a micrometre here) is allowed outside
    tol = 1e-6
    assert lo - tol <= com <= hi + tol, (com, lo, hi)


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_the_loop_reports_a_body_on_the_floor_at_rest_within_3_s(tmp_path, integrator):
    sim = resting_block(tmp_path, integrator)
    sim.warm_up()
    loop = SimulationLoop(sim, log_every=0)
    loop.start()
    try:
        t0 = time.monotonic()
        while not loop.at_rest and time.monotonic() - t0 < 3.0:
            time.sleep(0.02)
        assert loop.at_rest, f"{integrator}: not at rest after 3 s (t = {sim.time:.2f} s)"
    finally:
        loop.stop()
