"""The accuracy study's figures: error against cost per case, and the cantilever's grid
refinement (``accuracy.png``, ``cantilever_grid.png``)."""

from __future__ import annotations

import math
from pathlib import Path

from softbody_server.study.accuracy import ACCURATE, COLOURS, MARKERS, REAL_TIME, Plan


def _pareto(points):
    """Lowest error reached at or below each cost: ``[(cost, error)]`` sorted by cost."""
    best, front = math.inf, []
    for c, e in sorted(points):
        if e < best:
            best = e
            front.append((c, e))
    return front


def plot_accuracy(path: Path, rows, *, plan: Plan) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    names = [c.name for c in plan.cases]
    ncol = 3 if len(names) >= 5 else len(names) + 1
    nrow = math.ceil((len(names) + 1) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(5.2 * ncol, 4.2 * nrow), squeeze=False)
    flat = axes.ravel()
    for ax, name in zip(flat, names, strict=False):
        sub = [r for r in rows if r["case"] == name]
        stable = [r for r in sub if r["stable"] and r["position_error"] > 0]
        errs = [r["position_error"] for r in stable] or [1e-3]
        top = max(max(errs) * 3.0, 0.3)
        bottom = max(min(errs) / 3.0, 1e-12)
        for integ in plan.integrators:
            pts = [(r["cost_ms_per_s"], r["position_error"]) for r in stable
                   if r["integrator"] == integ]  # fmt: skip
            col = COLOURS.get(integ, "k")
            for r in stable:
                if r["integrator"] == integ:
                    ax.scatter(
                        r["cost_ms_per_s"],
                        r["position_error"],
                        marker=MARKERS.get(r["substeps_option"], "o"),
                        s=22,
                        color=col,
                        alpha=0.55,
                        linewidths=0,
                    )
            front = _pareto(pts)
            if front:
                ax.plot(*zip(*front, strict=True), color=col, lw=1.6, marker="o", ms=3.5)
            bad = [r["cost_ms_per_s"] for r in sub if r["integrator"] == integ and not r["stable"]]
            bad = [c for c in bad if math.isfinite(c) and c > 0]
            if bad:
                ax.scatter(bad, [top] * len(bad), marker="x", color=col, s=40, clip_on=False)
        ax.axvline(REAL_TIME, color="k", ls="--", lw=1)
        ax.text(REAL_TIME * 1.08, bottom * 2, "real time", rotation=90, fontsize=8)
        ax.axhline(ACCURATE, color="0.6", ls=":", lw=1)
        case = next(c for c in plan.cases if c.name == name)
        floor = case.extra.get("reference_floor")
        if floor and floor > bottom:
            ax.axhspan(bottom, floor, color="0.85", alpha=0.5, lw=0)
            ax.text(1.02, floor, " reference\n uncertainty", transform=ax.get_yaxis_transform(),
                    fontsize=7, va="top", color="0.4")  # fmt: skip
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_ylim(bottom, top)
        ax.set_title(name + (f" ({sub[0]['particles']} particles)" if sub else ""), fontsize=10)
        ax.set_xlabel("cost [wall ms per simulated s]")
        ax.set_ylabel("position error / body size")
        ax.grid(True, which="both", alpha=0.2)
    for ax in flat[len(names) :]:
        ax.axis("off")
    legend_ax = flat[len(names)] if len(names) < flat.size else flat[-1]
    handles = [Line2D([], [], color=COLOURS[i], lw=2, label=i) for i in plan.integrators]
    handles += [
        Line2D([], [], marker=m, ls="", color="0.3", label=f"substeps {k}")
        for k, m in MARKERS.items()
        if k in plan.substeps
    ]
    handles += [
        Line2D([], [], marker="x", ls="", color="0.3", label="unstable (top edge, at its cost)"),
        Line2D([], [], color="k", ls="--", label="real time (1000 ms per s)"),
        Line2D([], [], color="0.6", ls=":", label=f"{ACCURATE:.0%} of body size"),
    ]
    legend_ax.legend(handles=handles, loc="center", fontsize=9, frameon=False)
    fig.suptitle(
        "Accuracy against cost (lines: each integrator's best error at each cost; "
        f"dt {', '.join(f'{d * 1e3:g}' for d in plan.dts)} ms)",
        fontsize=11,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_grid(path: Path, grid_rows) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    ns = sorted({r["cells_across"] for r in grid_rows})
    first = [next(r for r in grid_rows if r["cells_across"] == n) for n in ns]
    static = [1e3 * r["sag_static"] for r in first]
    a1.plot(ns, static, "ko-", label="static solve (exact, lattice)")
    for integ, st in (("implicit-euler", "s--"), ("semi-implicit-euler", "^:")):
        sub = [r for r in grid_rows if r["integrator"] == integ]
        a1.plot(
            [r["cells_across"] for r in sub],
            [1e3 * r["sag_simulated"] for r in sub],
            st,
            color=COLOURS[integ],
            label=f"{integ}, dt 10 ms, after {2 if len(sub) else 0} s",
        )
    a1.axhline(1e3 * first[0]["sag_beam"], color="0.4", ls="-.", label="Euler-Bernoulli + shear")
    a1.set_xlabel("cells across the bar (grid refinement)")
    a1.set_ylabel("tip sag [mm]")
    a1.set_title("Cantilever static sag as the grid is refined")
    a1.legend(fontsize=8)
    a1.grid(alpha=0.3)
    for integ in ("implicit-euler", "semi-implicit-euler"):
        sub = [r for r in grid_rows if r["integrator"] == integ]
        a2.plot(
            [r["particles"] for r in sub],
            [r["cost_ms_per_s"] for r in sub],
            "o-",
            color=COLOURS[integ],
            label=integ + (" (auto substeps)" if integ != "implicit-euler" else ""),
        )
    a2.plot(
        [r["particles"] for r in first],
        [r["static_solve_ms"] for r in first],
        "k.--",
        label="direct static solve [ms, once]",
    )
    a2.axhline(REAL_TIME, color="k", ls="--", lw=1)
    a2.set_xscale("log")
    a2.set_yscale("log")
    a2.set_xlabel("particles")
    a2.set_ylabel("cost [wall ms per simulated s]")
    a2.set_title("What each refinement costs")
    a2.legend(fontsize=8)
    a2.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
