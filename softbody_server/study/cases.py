"""The study's scenes, each with the reference its errors are measured against.

- ``spring``: two particles on one spring, released stretched, no gravity, no damping
  (reference: the closed form, :func:`~softbody_server.study.theory.two_particle_motion`).
- ``cantilever``: a square bar of lattice cells pinned at one end, sagging under gravity, damped
  (references: a converged fine-step trajectory, and the static equilibrium of the same lattice
  solved directly, :func:`~softbody_server.study.theory.static_equilibrium`).
- ``bunny-soft|medium|stiff``: the bundled ``bunny`` on a coarse grid dropped on the floor and
  poked from the side (reference: ``rk4`` at a step 64× smaller than the finest tested).

The material of the cantilever is defined by a continuum Young's modulus and a total mass, so that
refining its grid converges to one bar: spring ``k = E h / c`` (``c`` from
:func:`~softbody_server.study.theory.lattice_moduli`), particle mass ``M / P``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from softbody_server.geometry.lattice import block_lattice
from softbody_server.physics import Simulator
from softbody_server.scene import (
    BodySpec,
    Effects,
    Floor,
    Material,
    Scene,
    ScriptedForce,
    Selector,
    build_simulation,
    scene_control,
    simulation_params,
)
from softbody_server.study import theory

GRAVITY = (0.0, -9.81, 0.0)

#: Bunny materials (particle mass 1 g; b gives each spring a damping ratio of 0.1).
BUNNY_MATERIALS = {"soft": 10.0, "medium": 1.0e3, "stiff": 1.0e5}
BUNNY_PARTICLE_MASS = 1.0e-3  # [kg]
BUNNY_RESOLUTION = 5  # cells along the bunny's longest side (112 particles)
#: The floor under the bunny is frictionless: Coulomb friction applied as a velocity projection
#: converges only slowly with the step on a stiff body (rk4 at 15.6 us and at 3.9 us differ by
#: 6-9 % of the body size with mu = 0.5 after the poke, 0.3 % with mu = 0), so with friction
#: no reference would resolve the integrators' own errors.
BUNNY_FRICTION = 0.0

#: The cantilever bar: length × side × side [m], continuum modulus [Pa], total mass [kg].
BAR_LENGTH, BAR_SIDE, BAR_YOUNG, BAR_MASS = 1.0, 0.2, 2.0e5, 1.0


def sample_times(start: float, stop: float, count: int) -> tuple[float, ...]:
    """``count`` times [s] from ``start`` to ``stop`` on the 10 ms grid (every tested frame step
    divides 10 ms, so every run samples exactly there)."""
    t = np.unique(np.round(np.linspace(start, stop, count) / 0.01).astype(int)) * 0.01
    return tuple(float(round(v, 6)) for v in t)


@dataclass
class Case:
    """One scene of the study: how to build it, for how long, and where it is compared."""

    name: str
    description: str
    scene: Scene
    lattice: Any
    seconds: float  # [s] simulated
    sample_times: tuple[float, ...]  # [s] where positions are compared
    size: float  # [m] body size the position error is divided by
    material: str = ""  # soft | medium | stiff | ""
    stretch: float = 0.0  # [m] spring case: initial extension
    extra: dict = field(default_factory=dict)

    def simulator(self, integrator: str, dt: float, substeps) -> Simulator:
        """A fresh simulator of this case (float64 kernels: the error measured is the
        integrator's, not round-off). The model is built once per body set and shared: a
        finalized model is never changed."""
        scene = self.scene.with_changes(
            integrator=integrator, dt=dt, substeps=substeps, precision="float64"
        )
        key = repr((scene.bodies, scene.effects.pins, scene.effects.floor))
        if key not in _MODELS:
            _MODELS[key] = build_simulation(scene)
        model, _, _, skin, body = _MODELS[key]
        sim = Simulator(model=model, params=simulation_params(scene),
                        control=scene_control(scene, model), skin=skin, body=body)  # fmt: skip
        if self.stretch:
            sim.state.x[0, 1] += self.stretch
            sim.state.x_prev[0, 1] += self.stretch
            sim.mark_good()
        return sim


_MODELS: dict[str, tuple] = {}  # built models by body set (voxelise the bunny once)


def spring_case(*, seconds: float = 1.0) -> Case:
    """Two 10 g particles on one spring of rest length 0.1 m, period 0.1 s, 10 % stretch."""
    mass, rest, period = 0.01, 0.1, 0.1
    stiffness = (mass / 2.0) * (2.0 * math.pi / period) ** 2
    lattice = block_lattice((2, 1, 1), spacing=rest, neighbours=6)
    scene = Scene(
        name="spring",
        bodies=[BodySpec(block=(2, 1, 1), size=rest, neighbours=6)],
        material=Material(stiffness=stiffness, damping=0.0, particle_mass=mass),
        effects=Effects(spring_damping=False),
    )
    return Case(
        name="spring",
        description="two particles, one spring (closed form)",
        scene=scene,
        lattice=lattice,
        seconds=seconds,
        sample_times=sample_times(0.1, seconds, 10),
        size=rest,
        stretch=0.1 * rest,
        extra={"mass": mass, "stiffness": stiffness, "rest_length": rest, "period": period},
    )


def cantilever_material(cells_across: int, *, neighbours: int = 26) -> dict:
    """Spring constant, particle mass, damping and drag of the bar at ``cells_across`` cells."""
    n = int(cells_across)
    h = BAR_SIDE / n
    shape = (round(BAR_LENGTH / h) + 1, n + 1, n + 1)
    particles = shape[0] * shape[1] * shape[2]
    classes = {6: (1, 0, 0), 18: (1, 1, 0), 26: (1, 1, 1)}[neighbours]
    per_k = theory.lattice_moduli(h, classes)["young"]  # E produced by k = 1 N/m
    k = BAR_YOUNG / per_k
    m = BAR_MASS / particles
    # fundamental bending mode of the continuum bar: 1.875² sqrt(E I / (rho A L^4))
    inertia = BAR_SIDE**4 / 12.0
    omega1 = 1.875**2 * math.sqrt(BAR_YOUNG * inertia / (BAR_MASS / BAR_LENGTH * BAR_LENGTH**4))
    return {
        "shape": shape,
        "spacing": h,
        "stiffness": k,
        "particle_mass": m,
        "damping": 2.0 * 0.05 * math.sqrt(k * m / 2.0),  # 5 % per spring: the high modes
        "drag": 2.0 * 0.7 * omega1 * m,  # 70 % of critical on the fundamental: settles in ~1 s
        "omega1": omega1,
    }


def cantilever_case(cells_across: int = 2, *, seconds: float = 2.0) -> Case:
    """The bar, clamped at x = 0 (every particle of that face pinned), under gravity."""
    mat = cantilever_material(cells_across)
    shape, h = mat["shape"], mat["spacing"]
    lattice = block_lattice(shape, spacing=h, neighbours=26, origin=(0.0, 1.0, 0.0))
    scene = Scene(
        name=f"cantilever-{cells_across}",
        bodies=[BodySpec(block=shape, size=BAR_LENGTH, neighbours=26, offset=(0.0, 1.0, 0.0))],
        material=Material(
            stiffness=mat["stiffness"], damping=mat["damping"], particle_mass=mat["particle_mass"]
        ),
        effects=Effects(
            gravity=GRAVITY,
            drag=mat["drag"],
            pins=[Selector(box=((-1.0, -10.0, -10.0), (0.5 * h, 10.0, 10.0)))],
        ),
    )
    rest = lattice.particle_pos
    pinned = rest[:, 0] <= 0.5 * h
    tip = rest[:, 0] >= rest[:, 0].max() - 0.5 * h
    k_springs = np.full(len(lattice.springs), mat["stiffness"])
    masses = np.full(rest.shape[0], mat["particle_mass"])
    static = theory.static_equilibrium(
        rest, lattice.springs, lattice.rest_length, k_springs, masses, GRAVITY, pinned
    )
    sag_static = float((rest[tip, 1] - static[tip, 1]).mean())
    side = BAR_SIDE
    sag_beam = theory.cantilever_deflection(
        length=BAR_LENGTH,
        side=side,
        young=BAR_YOUNG,
        poisson=theory.lattice_moduli(1.0, (1, 1, 1))["poisson"],
        line_load=BAR_MASS * 9.81 / BAR_LENGTH,
    )
    return Case(
        name="cantilever",
        description=f"cantilever bar, {cells_across} cells across, pinned, gravity",
        scene=scene,
        lattice=lattice,
        seconds=seconds,
        sample_times=sample_times(0.2, seconds, 10),
        size=BAR_LENGTH,
        extra={
            "cells_across": cells_across,
            "tip": tip,
            "pinned": pinned,
            "static_positions": static,
            "sag_static": sag_static,
            "sag_beam": sag_beam,
            **mat,
        },
    )


_BUNNY_LATTICE = {}


def bunny_lattice():
    """The bundled bunny voxelised at :data:`BUNNY_RESOLUTION` (built once per process)."""
    if "lat" not in _BUNNY_LATTICE:
        from softbody_server.geometry.body import build_body

        _BUNNY_LATTICE["lat"] = build_body("bunny", resolution=BUNNY_RESOLUTION).lattice
    return _BUNNY_LATTICE["lat"]


def bunny_case(material: str = "medium", *, seconds: float = 1.0) -> Case:
    """The bunny dropped 0.3 m onto a frictionless floor, poked sideways from 0.5 s to 0.8 s."""
    k = BUNNY_MATERIALS[material]
    m = BUNNY_PARTICLE_MASS
    lattice = bunny_lattice()
    offset = (0.0, 0.3, 0.0)
    rest = np.asarray(lattice.particle_pos) + np.asarray(offset)
    poke_x = rest[:, 0].max() - 0.25 * np.ptp(rest[:, 0])
    force = (-3.0 * m * 9.81, 0.0, 0.0)  # three times each poked particle's weight
    scene = Scene(
        name=f"bunny-{material}",
        bodies=[BodySpec(mesh="bunny", resolution=BUNNY_RESOLUTION, offset=offset)],
        material=Material(stiffness=k, damping=0.2 * math.sqrt(k * m / 2.0), particle_mass=m),
        effects=Effects(
            gravity=GRAVITY,
            floor=Floor(height=0.0, friction=BUNNY_FRICTION, restitution=0.0),
            forces=[
                ScriptedForce(
                    force=force,
                    start=0.5,
                    stop=0.8,
                    where=Selector(box=((poke_x, -10.0, -10.0), (10.0, 10.0, 10.0))),
                )
            ],
        ),
    )
    return Case(
        name=f"bunny-{material}",
        description=f"bunny ({material}, k={k:g} N/m), dropped and poked",
        scene=scene,
        lattice=lattice,
        seconds=seconds,
        sample_times=sample_times(0.2, seconds, 6),
        size=float(np.ptp(rest, axis=0).max()),
        material=material,
    )
