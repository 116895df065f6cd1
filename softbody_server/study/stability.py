"""The largest stable step of each explicit integrator, found by bisection, against theory.

For a full block of particles (undamped springs, no gravity) released from a small random
displacement that excites every mode, a step ``h`` counts as *stable* when after ``steps``
integrator steps no particle has moved more than ``GROWTH`` times the initial amplitude and the
watchdog stayed quiet. Bisection on ``h`` (one integrator step per frame, ``substeps = 1``)
brackets the limit; the theoretical bound is :func:`~softbody_server.study.theory.stability_bound`
at the block's exact ``ω_max`` (largest eigenvalue of ``M⁻¹K``). The simulator's own estimate
(:meth:`Simulator.critical_step`, a Gershgorin bound used by ``substeps = "auto"``) is reported
next to both.

``softbody study stability [--quick] [--out DIR]`` writes ``stability.csv`` and ``stability.md``.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from softbody_server.physics import Simulator
from softbody_server.scene import BodySpec, Effects, Material, Scene
from softbody_server.study import theory

GROWTH = 100.0  # amplitude growth that counts as unstable
AMPLITUDE = 1e-3  # initial random displacement, fraction of the spacing
EXPLICIT = ("semi-implicit-euler", "verlet", "rk4")


def block_simulator(
    neighbours: int,
    *,
    n: int = 6,
    spacing: float = 0.1,
    stiffness: float = 1.0e3,
    mass: float = 1.0e-2,
    integrator: str = "semi-implicit-euler",
    h: float = 1e-3,
    precision: str = "float64",
) -> Simulator:
    """An undamped ``n³`` block, no gravity, one integrator step of ``h`` per frame."""
    scene = Scene(
        name=f"block-{neighbours}",
        bodies=[BodySpec(block=(n, n, n), size=spacing * (n - 1), neighbours=neighbours)],
        material=Material(stiffness=stiffness, damping=0.0, particle_mass=mass),
        effects=Effects(spring_damping=False),
        integrator=integrator,
        dt=h,
        substeps=1,
        precision=precision,
    )
    return Simulator(scene)


def is_stable(sim: Simulator, *, steps: int, seed: int = 0) -> bool:
    """Perturb ``sim`` at rest, step ``steps`` frames; True when the motion stayed bounded."""
    rng = np.random.default_rng(seed)
    spacing = float(np.min(sim.model.rest_length))
    amp = AMPLITUDE * spacing
    disp = rng.uniform(-amp, amp, size=sim.state.x.shape)
    sim.state.x[...] = sim.model.rest_positions.T + disp
    sim.state.x_prev[...] = sim.state.x
    sim.state.v[...] = 0.0
    sim.mark_good()
    rest = sim.model.rest_positions
    limit = GROWTH * amp * math.sqrt(3.0)
    chunk = 50
    done = 0
    while done < steps:
        stats = sim.step(min(chunk, steps - done))
        if stats.events or sim.paused:
            return False
        done += stats.frames
        if np.abs(sim.positions - rest).max() > limit:
            return False
    return True


def largest_stable_step(
    integrator: str, neighbours: int, *, steps: int = 400, iterations: int = 12, **block
) -> dict:
    """Bisect the largest stable step [s] of ``integrator`` on a block (see module doc)."""
    probe = block_simulator(neighbours, integrator=integrator, **block)
    m = probe.model
    stiffness = probe.params.stiffness * m.stiffness_scale
    omega = theory.omega_max(
        m.rest_positions, m.springs, m.rest_length, stiffness, probe.params.particle_mass
    )
    bound = theory.stability_bound(integrator, omega, verlet_friction=probe.params.verlet_friction)
    critical = probe.critical_step()
    lo, hi = 0.5 * bound, 1.5 * bound
    if hi > 0.01:
        raise ValueError("the block's bound exceeds the 10 ms frame cap: stiffen the block")

    def stable(h):
        sim = block_simulator(neighbours, integrator=integrator, h=h, **block)
        return is_stable(sim, steps=steps)

    if not stable(lo) or stable(hi):
        raise RuntimeError(f"bisection bracket failed for {integrator}/{neighbours}")
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        if stable(mid):
            lo = mid
        else:
            hi = mid
    measured = 0.5 * (lo + hi)
    return {
        "integrator": integrator,
        "neighbours": neighbours,
        "stiffness": probe.params.stiffness,
        "particles": m.particle_count,
        "springs": m.spring_count,
        "omega_max": omega,
        "bound_ms": bound * 1e3,
        "measured_ms": measured * 1e3,
        "bracket_ms": (hi - lo) * 1e3,
        "measured_over_bound": measured / bound,
        "auto_estimate_ms": critical * 1e3,
        "measured_over_auto": measured / critical,
    }


IMPLICIT_STIFFNESS = (1.0e3, 1.0e5, 1.0e6)  # [N/m] the implicit ladder's blocks (1e3: the
# explicit block's material; 1e5 and 1e6 with 1 g particles: the stiff_block scene and beyond)
CAP = 0.01  # [s] the largest frame step a scene may ask for (params.MAX_DT)


def implicit_ladder(integrator: str, neighbours: int, *, stiffness: float = 1.0e3,
                    mass: float = 1.0e-2, steps: int = 400, n: int = 6) -> dict:  # fmt: skip
    """A backward-Euler integrator (``vbd``) has no stability limit to bisect: it is stepped
    with ``h`` = 1, 2, 4, ... times the explicit bound 2/ω_max, up to the 10 ms cap, on the
    same perturbed block (see module doc); ``measured_ms`` is the largest ``h`` of that ladder
    that stayed stable (the cap when all did), ``measured_over_bound`` how far beyond
    semi-implicit Euler's limit that is."""
    probe = block_simulator(neighbours, integrator=integrator, stiffness=stiffness, mass=mass,
                            n=n)  # fmt: skip
    m = probe.model
    omega = theory.omega_max(
        m.rest_positions, m.springs, m.rest_length, probe.params.stiffness * m.stiffness_scale,
        mass,
    )  # fmt: skip
    bound = theory.stability_bound("semi-implicit-euler", omega)
    ladder, h = [], bound
    while h < CAP:
        ladder.append(h)
        h *= 2.0
    ladder.append(CAP)
    measured, failed = 0.0, None
    for h in ladder:
        sim = block_simulator(neighbours, integrator=integrator, stiffness=stiffness, mass=mass,
                              h=h, n=n)  # fmt: skip
        if not is_stable(sim, steps=steps):
            failed = h
            break
        measured = h
    return {
        "integrator": integrator,
        "neighbours": neighbours,
        "stiffness": stiffness,
        "particles": m.particle_count,
        "springs": m.spring_count,
        "omega_max": omega,
        "bound_ms": float("inf"),
        "measured_ms": measured * 1e3,
        "bracket_ms": float("nan") if failed is None else (failed - measured) * 1e3,
        "measured_over_bound": measured / bound,
        "auto_estimate_ms": probe.critical_step() * 1e3,
        "measured_over_auto": measured / probe.critical_step(),
    }


def run_stability(out_dir, *, quick: bool = False, progress: bool = True, log=print) -> dict:
    """Bisection for every explicit integrator × 6/18/26, and the implicit ladder of ``vbd``
    (every neighbourhood, then the stiff materials); writes stability.csv and .md."""
    from tqdm import tqdm

    from softbody_server.study.accuracy import write_csv

    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    opts = {"steps": 200, "iterations": 7, "n": 4} if quick else {"steps": 400, "iterations": 12}
    combos = [(i, n) for i in EXPLICIT for n in (6, 18, 26)]
    rows = []
    ladder = [(1.0e3, 1.0e-2, nb) for nb in (6, 18, 26)]
    ladder += [(k, 1.0e-3, 26) for k in IMPLICIT_STIFFNESS[1:]]
    total = len(combos) + len(ladder)
    bar = tqdm(total=total, desc="stability", unit="case", disable=not progress)
    for integ, nb in combos:
        rows.append(largest_stable_step(integ, nb, **opts))
        bar.update()
    n = opts.get("n", 6)
    for k, mass, nb in ladder:
        rows.append(implicit_ladder("vbd", nb, stiffness=k, mass=mass, steps=opts["steps"], n=n))
        bar.update()
    bar.close()
    csv_path = out / "stability.csv"
    write_csv(csv_path, rows)
    md_path = out / "stability.md"
    md_path.write_text(stability_markdown(rows, quick=quick, **opts), encoding="utf-8")
    seconds = time.perf_counter() - t0
    log(f"study stability: {len(rows)} bisections, {seconds:.1f} s; wrote {csv_path}, {md_path}")
    return {"rows": rows, "paths": [csv_path, md_path], "seconds": seconds}


def stability_markdown(rows, *, quick: bool, steps: int, iterations: int, n: int = 6) -> str:
    lines = [
        "# Largest stable step of the explicit integrators",
        "",
        f"Generated by `softbody study stability{' --quick' if quick else ''}`: a {n}×{n}×{n}",
        "block, k = 1000 N/m, m = 10 g, spacing 0.1 m, no damping, no gravity, released from a",
        f"random displacement of {AMPLITUDE:g} × spacing; a step is stable when after {steps}",
        f"steps nothing grew beyond {GROWTH:g}× ({iterations} bisection halvings). Theory:",
        "2/ω_max (semi-implicit Euler), sqrt(4 − 2f)/ω_max (Verlet, f = 0.01), 2√2/ω_max (RK4),",
        "with ω_max the block's largest eigenfrequency. `auto` is the simulator's own estimate",
        '(Gershgorin bound of `critical_step()`) that `substeps = "auto"` divides by 0.9.',
        "",
        "| integrator | neighbours | ω_max [rad/s] | theory [ms] | measured [ms] "
        "| measured / theory | auto estimate [ms] | measured / auto |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in (r for r in rows if math.isfinite(r["bound_ms"])):
        lines.append(
            f"| {r['integrator']} | {r['neighbours']} | {r['omega_max']:.4g} | "
            f"{r['bound_ms']:.4g} | {r['measured_ms']:.4g} | {r['measured_over_bound']:.3f} | "
            f"{r['auto_estimate_ms']:.4g} | {r['measured_over_auto']:.2f} |"
        )
    implicit = [r for r in rows if not math.isfinite(r["bound_ms"])]
    if implicit:
        lines += [
            "",
            "## vbd (backward Euler): no limit to bisect",
            "",
            "Stepped at 1, 2, 4, ... times semi-implicit Euler's bound 2/ω_max up to the 10 ms",
            "cap on the same perturbed block (k = 1000 N/m with 10 g; then the stiff materials",
            "with 1 g particles, 26 neighbours). Largest step of that ladder that stayed stable:",
            "",
            "| integrator | neighbours | k [N/m] | ω_max [rad/s] | 2/ω_max [ms] "
            "| stable up to [ms] | × explicit bound |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in implicit:
            lines.append(
                f"| {r['integrator']} | {r['neighbours']} | {r['stiffness']:.0e} | "
                f"{r['omega_max']:.4g} | {2e3 / r['omega_max']:.3g} | {r['measured_ms']:.4g} | "
                f"{r['measured_over_bound']:.0f} |"
            )
    return "\n".join(lines) + "\n"
