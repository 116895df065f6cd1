"""Step-time benchmarks (``softbody bench``, ``scripts/bench_step.py``, ``bench_effects.py``)."""

from __future__ import annotations

import time

import numpy as np

from softbody_server.physics.kernels.checks import numba_threads
from softbody_server.physics.simulator import Simulator
from softbody_server.scene import (
    BodySpec,
    Effects,
    Floor,
    Material,
    Scene,
    Selector,
    Volume,
    default_scene,
)

BENCH_MATERIAL = Material(stiffness=500.0, damping=0.05, particle_mass=0.01)
GRAVITY = (0.0, -9.81, 0.0)


def block_scene(
    resolution: int,
    *,
    neighbours: int = 26,
    integrator: str = "semi-implicit-euler",
    precision: str = "float32",
    effects: Effects | None = None,
    material: Material = BENCH_MATERIAL,
) -> Scene:
    """A full ``resolution``^3 block (0.1 m spacing) with gravity and spring damping."""
    n = int(resolution)
    return Scene(
        name=f"block{n}",
        bodies=[
            BodySpec(
                block=(n, n, n),
                size=0.1 * max(n - 1, 1),
                neighbours=neighbours,
                offset=(0.0, 0.5, 0.0),
            )
        ],  # fmt: skip
        material=material,
        effects=effects if effects is not None else Effects(gravity=(0.0, -9.81, 0.0)),
        integrator=integrator,
        precision=precision,
        substeps=1,
    )


def mesh_scene(
    mesh: str,
    resolution: int,
    *,
    neighbours: int = 26,
    integrator: str = "semi-implicit-euler",
    precision: str = "float32",
    damping: bool = True,
    gravity: bool = True,
    floor: bool = True,
    volume: bool = True,
) -> Scene:
    """The viewer's scene for ``mesh`` at ``resolution`` (default material, auto substeps, the
    body dropped onto a floor under gravity, inversion recovery), with each of damping, gravity,
    floor and volume switchable."""
    scene = default_scene(mesh, resolution=resolution, neighbours=neighbours, floor=floor,
                          volume=volume)  # fmt: skip
    scene.effects.spring_damping = damping
    scene.effects.gravity = GRAVITY if gravity else (0.0, 0.0, 0.0)
    scene.integrator = integrator
    scene.precision = precision
    return scene


def time_steps(sim: Simulator, steps: int, *, warmup: int = 3) -> dict:
    """Median/min/p90 wall time [ms] of ``steps`` raw integrator steps after ``warmup`` steps;
    ``compile_ms`` is the first step's time minus the median (JIT compile or cache load)."""
    h = min(sim.params.dt, 0.9 * sim.critical_step())
    if sim.params.integrator == "implicit-euler":
        h = sim.params.dt
    t0 = time.perf_counter()
    sim.substep(h)
    first = 1e3 * (time.perf_counter() - t0)
    for _ in range(max(warmup - 1, 0)):
        sim.substep(h)
    times = np.empty(steps)
    for i in range(steps):
        t0 = time.perf_counter()
        sim.substep(h)
        times[i] = time.perf_counter() - t0
    times *= 1e3
    med = float(np.median(times))
    finite = bool(np.isfinite(np.asarray(sim.positions)).all())
    return {
        "ms_per_step": med,
        "min_ms": float(times.min()),
        "p90_ms": float(np.percentile(times, 90)),
        "compile_ms": max(first - med, 0.0),
        "h_s": h,
        "finite": finite,
    }


def bench_step(
    resolution: int,
    *,
    neighbours: int = 26,
    integrator: str = "semi-implicit-euler",
    steps: int = 100,
    precision: str = "float32",
    mesh: str | None = None,
    damping: bool | None = None,
    gravity: bool | None = None,
    floor: bool | None = None,
    volume: bool | None = None,
) -> dict:
    """Figures of ``softbody bench step``: a full block (``mesh=None``; gravity and spring
    damping, no floor, :data:`BENCH_MATERIAL`) or a bundled mesh at ``resolution`` as the viewer
    builds it (:func:`mesh_scene`). ``damping, gravity, floor``: None keeps that default.
    ``ms_per_frame`` is ``ms_per_step`` times the scene's substeps per 10 ms frame (auto for a
    mesh; for a block, from the same stability rule)."""
    if mesh is None:
        eff = Effects(
            gravity=GRAVITY if gravity in (None, True) else (0.0, 0.0, 0.0),
            spring_damping=damping in (None, True),
            floor=Floor() if floor else None,
            volume=Volume() if volume else None,
        )
        scene = block_scene(resolution, neighbours=neighbours, integrator=integrator,
                            precision=precision, effects=eff)  # fmt: skip
    else:
        flags = {k: v for k, v in (("damping", damping), ("gravity", gravity), ("floor", floor),
                                   ("volume", volume)) if v is not None}  # fmt: skip
        scene = mesh_scene(mesh, resolution, neighbours=neighbours, integrator=integrator,
                           precision=precision, **flags)  # fmt: skip
    scene.substeps = "auto"  # only for ms_per_frame: the timed steps are raw substeps of h
    sim = Simulator(scene)
    substeps = sim.substep_count()
    result = {
        "body": "block" if mesh is None else mesh,
        "resolution": int(resolution),
        "particles": sim.model.particle_count,
        "springs": sim.model.spring_count,
        "neighbours": neighbours,
        "integrator": integrator,
        "precision": precision,
        "threads": numba_threads(),
        "parallel": sim._arrays.parallel,
    }
    result["effects"] = sim.describe()["effects"]
    result.update(time_steps(sim, steps))
    result["substeps"] = substeps
    result["dt"] = sim.params.dt
    result["ms_per_frame"] = result["ms_per_step"] * substeps
    tuner = getattr(sim.solver, "tuner", None)
    result["threads_used"] = tuner.best() if tuner is not None else 1
    if integrator == "implicit-euler":
        result["cg_iterations"] = sim.solver.last_iterations
    return result


def effect_configurations(resolution: int) -> dict[str, Effects]:
    """Springs only, one effect at a time, all effects, and all declared but switched off."""
    top = 0.5 + 0.1 * (resolution - 1) - 1e-6
    g = (0.0, -9.81, 0.0)
    return {
        "springs only": Effects(spring_damping=False),
        "declared, all off": Effects(
            spring_damping=False,
            drag=0.0,
            velocity_clamp=0.0,
            global_force=(0.0, 0.0, 0.0),
            pins=[],
            forces=[],
        ),  # fmt: skip
        "+ spring damping": Effects(),
        "+ gravity": Effects(spring_damping=False, gravity=g),
        "+ floor": Effects(spring_damping=False, floor=Floor(height=0.6)),
        "+ pins": Effects(spring_damping=False, pins=[Selector(above=top)]),
        "+ drag": Effects(spring_damping=False, drag=0.001),
        "+ velocity clamp": Effects(spring_damping=False, velocity_clamp=10.0),
        "+ global force": Effects(spring_damping=False, global_force=(0.0, 0.0, 0.01)),
        "+ local force": "local",
        "all effects": Effects(
            gravity=g,
            drag=0.001,
            velocity_clamp=10.0,
            global_force=(0.0, 0.0, 0.01),
            floor=Floor(height=0.6),
            pins=[Selector(above=top)],
        ),  # fmt: skip
    }


def bench_effects(
    resolution: int,
    *,
    neighbours: int = 26,
    integrator: str = "semi-implicit-euler",
    steps: int = 100,
    precision: str = "float32",
) -> list[dict]:
    """One row per configuration of :func:`effect_configurations` (ms per step)."""
    rows = []
    for name, eff in effect_configurations(resolution).items():
        local = eff == "local"
        if local:
            eff = Effects(spring_damping=False)
        sim = Simulator(block_scene(resolution, neighbours=neighbours, integrator=integrator,
                                    precision=precision, effects=eff))  # fmt: skip
        if local or name == "all effects":
            sim.set_local_force(np.arange(0, sim.model.particle_count, 10), [0.0, 0.0, 0.01])
        r = time_steps(sim, steps)
        r.update(
            configuration=name,
            effects=[k for k, v in sim._arrays.effects._asdict().items() if v],
            particles=sim.model.particle_count,
            springs=sim.model.spring_count,
        )
        rows.append(r)
    return rows
