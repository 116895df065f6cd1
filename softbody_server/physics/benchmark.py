"""Step-time benchmarks (``softbody bench``, ``scripts/bench_step.py``, ``bench_effects.py``)."""

from __future__ import annotations

import time

import numpy as np

from softbody_server.physics.kernels import numba_threads
from softbody_server.physics.simulator import Simulator
from softbody_server.scene import BodySpec, Effects, Floor, Material, Scene, Selector

BENCH_MATERIAL = Material(stiffness=500.0, damping=0.05, particle_mass=0.01)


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
) -> dict:
    """Step a full block with gravity and spring damping; figures of ``softbody bench step``."""
    sim = Simulator(
        block_scene(resolution, neighbours=neighbours, integrator=integrator, precision=precision)
    )
    result = {
        "resolution": int(resolution),
        "particles": sim.model.particle_count,
        "springs": sim.model.spring_count,
        "neighbours": neighbours,
        "integrator": integrator,
        "precision": precision,
        "threads": numba_threads(),
        "parallel": sim._arrays.parallel,
    }
    result.update(time_steps(sim, steps))
    tuner = sim._arrays.work.get("tuner")
    result["threads_used"] = tuner.best() if tuner is not None else 1
    if integrator == "implicit-euler":
        result["cg_iterations"] = sim._arrays.last_iterations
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
