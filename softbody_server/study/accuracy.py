"""The accuracy-versus-time study: every integrator × frame step × substeps on every case.

``softbody study accuracy [--quick] [--out DIR]`` (and ``scripts/study_accuracy.py``) call
:func:`run_study`, which writes into ``DIR``:

- ``accuracy.csv``: one row per run (case, integrator, dt, substeps, step h, stable, errors,
  energy, cost in wall ms per simulated second).
- ``accuracy.png``: error against cost, log-log, one panel per case, one curve per integrator
  (its Pareto front: the lowest error reached at each cost), the real-time line marked, unstable
  runs drawn as ``x`` on the top edge at the cost they had reached.
- ``cantilever_grid.csv`` / ``cantilever_grid.png``: the cantilever's static sag as its grid is
  refined (direct static solve, simulated, and the Euler–Bernoulli + Timoshenko beam) and what
  each refinement costs.
- ``accuracy.md``: the tables, and a summary of the cheapest accurate choice per material.
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from softbody_server.params import INTEGRATORS
from softbody_server.study import cases as cs
from softbody_server.study import reference, runner, theory

DTS_FULL = (0.01, 0.005, 0.002, 0.001, 0.0005, 0.00025)  # [s]
DTS_QUICK = (0.01, 0.002, 0.0005)
SUBSTEPS_FULL = (1, 4, "auto")
SUBSTEPS_QUICK = (1, "auto")
REFERENCE_FACTOR = 64  # reference step = finest tested step / 64
GRID_FULL = (1, 2, 3, 4, 5, 6)  # cells across the cantilever
GRID_QUICK = (1, 2, 3)
ACCURATE = 0.01  # position error (fraction of body size) counted as "accurate"
REAL_TIME = 1000.0  # [wall ms per simulated s]

COLOURS = {
    "semi-implicit-euler": "tab:blue",
    "verlet": "tab:orange",
    "rk4": "tab:green",
    "implicit-euler": "tab:red",
    "vbd": "tab:purple",
}
MARKERS = {1: "o", 4: "s", "auto": "^"}

FIELDS = [
    "case",
    "material",
    "particles",
    "integrator",
    "dt_ms",
    "substeps_option",
    "substeps",
    "h_ms",
    "stable",
    "failure",
    "position_error",
    "period_error",
    "energy_drift",
    "energy_gain",
    "static_error",
    "cost_ms_per_s",
    "real_time",
]


@dataclass
class Plan:
    """What a study run covers."""

    cases: list
    integrators: tuple
    dts: tuple
    substeps: tuple
    grid: tuple
    quick: bool


def make_plan(*, quick: bool) -> Plan:
    if quick:
        case_list = [
            cs.spring_case(seconds=0.5),
            cs.cantilever_case(2, seconds=0.6),
            cs.bunny_case("medium", seconds=0.6),
        ]
        return Plan(case_list, INTEGRATORS, DTS_QUICK, SUBSTEPS_QUICK, GRID_QUICK, True)
    case_list = [cs.spring_case(), cs.cantilever_case(2)] + [
        cs.bunny_case(m) for m in cs.BUNNY_MATERIALS
    ]
    return Plan(case_list, INTEGRATORS, DTS_FULL, SUBSTEPS_FULL, GRID_FULL, False)


def _work_units(case, integrator, dt, substeps) -> float:
    """A rough relative cost of one run, for the progress bar's time-left estimate."""
    sim = case.simulator(integrator, dt, substeps)
    per_step = {"rk4": 4.0, "implicit-euler": 12.0, "vbd": 12.0}.get(integrator, 1.0)
    return (case.seconds / dt) * (sim.substep_count() * per_step + 3.0)


def spring_reference(case) -> np.ndarray:
    """Closed-form positions ``(T, 2, 3)`` [m] of the two particles at the sample times."""
    e = case.extra
    t = np.asarray(case.sample_times)
    r = theory.two_particle_motion(
        t,
        mass=e["mass"],
        stiffness=e["stiffness"],
        damping=0.0,
        rest_length=e["rest_length"],
        stretch=case.stretch,
    )
    rest = case.lattice.particle_pos
    centre = 0.5 * (rest[0] + rest[1]) + np.array([0.5 * case.stretch, 0.0, 0.0])
    ref = np.repeat(centre[None, None, :], len(t), axis=0).repeat(2, axis=1)
    ref[:, 0, 0] -= 0.5 * r
    ref[:, 1, 0] += 0.5 * r
    return ref


def _substep_options(case, integrator, dt, options):
    """The substep options of one (integrator, dt), without duplicates of the same count
    ("auto" first, so that the guard's choice keeps its name when a fixed count equals it)."""
    seen, out = set(), []
    for opt in sorted(options, key=lambda o: o != "auto"):
        n = case.simulator(integrator, dt, opt).substep_count()
        if n in seen:
            continue
        seen.add(n)
        out.append(opt)
    return out


def _warm(case, integrators) -> None:
    """Compile every kernel variant the case uses before anything is timed."""
    for integ in integrators:
        sim = case.simulator(integ, 0.001, 1)
        sim.step(2)
        if case.scene.effects.forces:
            sim.set_local_force([0], (0.001, 0.0, 0.0))
            sim.step(1)


def run_study(
    out_dir, *, quick: bool = False, progress: bool = True, threads: int | None = 1, log=print
) -> dict:
    """Run the whole study and write its CSV/PNG/Markdown files into ``out_dir``.

    ``threads``: numba threads while the study runs (``None``: leave as is). Every body here is
    far below the simulator's serial threshold (4096 particles), so its explicit kernels run
    serially anyway; one thread makes the implicit solver's parallel PCG kernels do the same
    (on a shared 2-core machine their thread hand-off costs more than their work).

    Returns a dict with ``rows`` (accuracy rows), ``grid`` (cantilever grid rows), ``paths`` and
    ``seconds`` (wall time of the study).
    """
    import numba

    old_threads = numba.get_num_threads()
    if threads is not None:
        numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    try:
        return _run_study(Path(out_dir), quick=quick, progress=progress, log=log)
    finally:
        numba.set_num_threads(old_threads)


def _run_study(out: Path, *, quick: bool, progress: bool, log) -> dict:
    from tqdm import tqdm

    t_start = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    plan = make_plan(quick=quick)
    finest = min(plan.dts)
    h_ref = finest / REFERENCE_FACTOR

    jobs = []
    for case in plan.cases:
        for integ in plan.integrators:
            for dt in plan.dts:
                for opt in _substep_options(case, integ, dt, plan.substeps):
                    jobs.append((case, integ, dt, opt, _work_units(case, integ, dt, opt)))
    ref_jobs = [c for c in plan.cases if c.name != "spring"]
    ref_units = {c.name: 1.25 * _work_units(c, "rk4", finest, REFERENCE_FACTOR) for c in ref_jobs}
    grid_units = {n: 2000.0 * n**3 for n in plan.grid}
    total = sum(j[4] for j in jobs) + sum(ref_units.values()) + sum(grid_units.values())

    bar = tqdm(
        total=total,
        disable=not progress,
        unit="work",
        bar_format="{l_bar}{bar}| {percentage:3.0f}% [{elapsed}<{remaining}] {postfix}",
    )
    references = {}
    for case in plan.cases:
        bar.set_postfix_str(f"warming up {case.name}")
        _warm(case, plan.integrators)
        if case.name == "spring":
            references[case.name] = spring_reference(case)
            continue
        bar.set_postfix_str(f"reference {case.name} (rk4, h={h_ref * 1e6:.2f} us)")
        ref = runner.run_case(
            case,
            "rk4",
            finest,
            REFERENCE_FACTOR,
            frame=lambda sim: reference.rk4_frame(sim, REFERENCE_FACTOR),
        )
        if not ref.stable:
            raise RuntimeError(f"the rk4 reference of {case.name} is unstable: {ref.failure}")
        references[case.name] = ref.samples
        case.extra["reference_final"] = ref.final
        # how far the reference itself is from converged: the same rk4 at a 4x larger step
        coarse = runner.run_case(
            case,
            "rk4",
            finest,
            REFERENCE_FACTOR // 4,
            frame=lambda sim: reference.rk4_frame(sim, REFERENCE_FACTOR // 4),
        )
        case.extra["reference_floor"] = runner.position_error(coarse, ref.samples, case.size)
        bar.update(ref_units[case.name])

    rows = []
    for case, integ, dt, opt, units in jobs:
        bar.set_postfix_str(f"{case.name} {integ} dt={dt * 1e3:g}ms substeps={opt}")
        run = runner.run_case(case, integ, dt, opt, record_separation=case.name == "spring")
        rows.append(_row(case, run, references[case.name]))
        bar.update(units)

    grid_rows = []
    for n in plan.grid:
        bar.set_postfix_str(f"cantilever grid {n} cells across")
        grid_rows.extend(_grid_rows(n, seconds=0.6 if quick else 2.0))
        bar.update(grid_units[n])
    bar.close()

    paths = write_outputs(out, rows, grid_rows, plan=plan, h_ref=h_ref)
    seconds = time.perf_counter() - t_start
    log(f"study accuracy: {len(rows)} runs, {seconds:.1f} s; wrote {', '.join(map(str, paths))}")
    return {"rows": rows, "grid": grid_rows, "paths": paths, "seconds": seconds}


def _row(case, run: runner.Run, reference) -> dict:
    size = case.size
    row = {
        "case": case.name,
        "material": case.material,
        "particles": int(reference.shape[1]),
        "integrator": run.integrator,
        "dt_ms": run.dt * 1e3,
        "substeps_option": run.substeps_option,
        "substeps": run.substeps,
        "h_ms": run.h * 1e3,
        "stable": run.stable,
        "failure": run.failure,
        "position_error": runner.position_error(run, reference, size),
        "period_error": math.nan,
        "energy_drift": math.nan,
        "energy_gain": runner.energy_gain(run),
        "static_error": math.nan,
        "cost_ms_per_s": run.cost_ms_per_s,
    }
    if case.name == "spring" and run.stable:
        t = np.arange(run.separation.size) * run.dt
        period = theory.measured_period(t, run.separation - case.extra["rest_length"])
        row["period_error"] = abs(period - case.extra["period"]) / case.extra["period"]
        row["energy_drift"] = runner.energy_drift(run)
    if case.name == "cantilever" and run.stable:
        tip = case.extra["tip"]
        rest = case.lattice.particle_pos
        sag = float((rest[tip, 1] - run.final[tip, 1]).mean())
        row["static_error"] = abs(sag - case.extra["sag_static"]) / case.extra["sag_static"]
    row["real_time"] = bool(run.stable and row["cost_ms_per_s"] <= REAL_TIME)
    return row


def _grid_rows(n: int, *, seconds: float) -> list[dict]:
    """Static sag (direct solve, and simulated to rest) and cost at ``n`` cells across."""
    t0 = time.perf_counter()
    case = cs.cantilever_case(n, seconds=seconds)
    static_ms = 1e3 * (time.perf_counter() - t0)
    rest = case.lattice.particle_pos
    tip = case.extra["tip"]
    rows = []
    for integ, opt in (("implicit-euler", 1), ("semi-implicit-euler", "auto")):
        warm = case.simulator(integ, 0.01, opt)
        warm.step(1)
        run = runner.run_case(case, integ, 0.01, opt)
        sag = float((rest[tip, 1] - run.final[tip, 1]).mean()) if run.stable else math.nan
        rows.append(
            {
                "cells_across": n,
                "particles": int(rest.shape[0]),
                "spacing_m": case.extra["spacing"],
                "stiffness": case.extra["stiffness"],
                "particle_mass": case.extra["particle_mass"],
                "integrator": integ,
                "dt_ms": 10.0,
                "substeps": run.substeps,
                "stable": run.stable,
                "sag_simulated": sag,
                "sag_static": case.extra["sag_static"],
                "sag_beam": case.extra["sag_beam"],
                "static_solve_ms": static_ms,
                "cost_ms_per_s": run.cost_ms_per_s,
            }
        )
    return rows


# -- outputs ------------------------------------------------------------------------------------


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if math.isnan(v):
            return ""
        return f"{v:.3g}"
    return str(v)


def write_csv(path: Path, rows: list[dict], fields: list[str] | None = None) -> None:
    fields = fields or list(rows[0].keys())
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r[k]) if isinstance(r[k], float) else r[k] for k in fields})


def write_outputs(out: Path, rows, grid_rows, *, plan: Plan, h_ref: float) -> list[Path]:
    paths = [out / "accuracy.csv", out / "cantilever_grid.csv"]
    write_csv(paths[0], rows, FIELDS)
    write_csv(paths[1], grid_rows)
    from softbody_server.study.plots import plot_accuracy, plot_grid

    paths.append(plot_accuracy(out / "accuracy.png", rows, plan=plan))
    paths.append(plot_grid(out / "cantilever_grid.png", grid_rows))
    md = out / "accuracy.md"
    md.write_text(markdown(rows, grid_rows, plan=plan, h_ref=h_ref), encoding="utf-8")
    paths.append(md)
    return paths


def best_choices(rows, *, tolerance: float = ACCURATE) -> list[dict]:
    """Per case: the cheapest stable run whose position error is within ``tolerance``."""
    out = []
    for name in dict.fromkeys(r["case"] for r in rows):
        ok = [r for r in rows if r["case"] == name and r["stable"]
              and r["position_error"] <= tolerance]  # fmt: skip
        if ok:
            out.append(min(ok, key=lambda r: r["cost_ms_per_s"]))
    return out


def _section(title: str, *columns: str) -> list[str]:
    """A Markdown section heading and the header of its table."""
    return ["", f"## {title}", "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]


def markdown(rows, grid_rows, *, plan: Plan, h_ref: float) -> str:
    lines = [
        "# Accuracy against cost",
        "",
        f"Generated by `softbody study accuracy{' --quick' if plan.quick else ''}`.",
        "Position error: the largest (over the sample times) RMS particle distance to the",
        "reference, divided by the body size. References: closed form (spring); `rk4` at",
        f"h = {h_ref * 1e6:.3g} us (the finest tested step / {REFERENCE_FACTOR}) for the",
        "cantilever and the bunny. Cost: wall ms inside `Simulator.step` per simulated second",
        "(real time = 1000). Kernels run in float64, numba on one thread.",
        "",
        "Reference uncertainty (rk4 at 4× the reference step against the reference; errors",
        "below it are not resolved): "
        + ", ".join(
            f"{c.name} {c.extra['reference_floor']:.2g}"
            for c in plan.cases
            if "reference_floor" in c.extra
        )
        + ".",
        "",
        "## Cheapest run within 1 % of the body size",
        "",
        "| case | integrator | dt [ms] | substeps | h [ms] | error | cost [ms/s] |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in best_choices(rows):
        lines.append(
            f"| {r['case']} | {r['integrator']} | {r['dt_ms']:g} | {r['substeps_option']} "
            f"({r['substeps']}) | {r['h_ms']:.3g} | {r['position_error']:.2g} | "
            f"{r['cost_ms_per_s']:.3g} |"
        )
    lines += _section(
        "Frame step 10 ms: implicit against substepping",
        "case", "integrator", "substeps", "error", "cost [ms/s]",
    )  # fmt: skip
    for r in rows:
        if r["dt_ms"] == 10.0 and (
            r["integrator"] == "implicit-euler" or r["substeps_option"] == "auto"
        ):
            status = f"{r['position_error']:.2g}" if r["stable"] else "unstable"
            lines.append(
                f"| {r['case']} | {r['integrator']} | {r['substeps_option']} ({r['substeps']}) "
                f"| {status} | {r['cost_ms_per_s']:.3g} |"
            )
    lines += _section(
        "Cantilever: static sag against grid refinement",
        "cells across", "particles", "integrator", "substeps", "sag sim [mm]", "sag static [mm]",
        "beam theory [mm]", "cost [ms/s]",
    )  # fmt: skip
    for r in grid_rows:
        lines.append(
            f"| {r['cells_across']} | {r['particles']} | {r['integrator']} | {r['substeps']} | "
            f"{1e3 * r['sag_simulated']:.3g} | {1e3 * r['sag_static']:.3g} | "
            f"{1e3 * r['sag_beam']:.3g} | {r['cost_ms_per_s']:.3g} |"
        )
    grid_ns = sorted({r["cells_across"] for r in grid_rows})
    if len(grid_ns) >= 2:
        n1, n2 = grid_ns[-2], grid_ns[-1]
        s1 = next(r["sag_static"] for r in grid_rows if r["cells_across"] == n1)
        s2 = next(r["sag_static"] for r in grid_rows if r["cells_across"] == n2)
        limit = (n2 * s2 - n1 * s1) / (n2 - n1)  # Richardson, error ~ h ~ 1/n
        lines += [
            "",
            f"Richardson extrapolation (error ∝ h) from {n1} and {n2} cells across: "
            f"{1e3 * limit:.3g} mm, against {1e3 * grid_rows[0]['sag_beam']:.3g} mm from "
            "Euler–Bernoulli + Timoshenko shear for the lattice's continuum modulus "
            "(E = 2.7 k/h, ν = 0.35 for 26 neighbours). Coarse lattices are stiffer than the "
            "continuum: their surface particles miss springs.",
        ]
    lines += _section(
        "Every run",
        "case", "integrator", "dt [ms]", "substeps", "h [ms]", "status", "position error",
        "period err", "energy drift / gain", "static err", "cost [ms/s]",
    )  # fmt: skip
    for r in rows:
        status = "ok" if r["stable"] else "unstable"
        energy = r["energy_drift"] if r["case"] == "spring" else r["energy_gain"]
        lines.append(
            f"| {r['case']} | {r['integrator']} | {r['dt_ms']:g} | {r['substeps_option']} "
            f"({r['substeps']}) | {r['h_ms']:.3g} | {status} | {_fmt(r['position_error'])} | "
            f"{_fmt(r['period_error'])} | {_fmt(energy)} | {_fmt(r['static_error'])} | "
            f"{_fmt(r['cost_ms_per_s'])} |"
        )
    return "\n".join(lines) + "\n"
