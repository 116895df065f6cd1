"""Step time against particle count for 6, 18 and 26 neighbours (the thesis's step-time figure),
and the bundled meshes as users run them.

Full N x N x N blocks with gravity and spring damping, semi-implicit Euler (``--integrator`` to
change), float32 kernels. Each point: the median (and minimum) of ``--steps`` warm integrator
steps (the first, compiling or cache-loading step is excluded and reported as ``compile_ms``).
The 10 ms frame budget is drawn in; the 13^3 and 47^3 targets of issue 3 are printed.

Meshes (``--meshes``, default bunny, torus, sphere): each at the viewer's grid resolutions
(``--mesh-resolutions``) with its scene's effects (default material, damping, gravity, floor,
26 neighbours) and auto substeps; ``ms_per_frame`` = substeps x ms per step is what a 10 ms frame
costs (the right-hand panel; real time needs it below 10 ms with room for the server).

Writes ``step_time.csv`` and ``step_time.png`` to ``--out`` (default ``bench_out/``).

    python scripts/bench_step.py [--out bench_out] [--steps 100] [--max-resolution 47] [--quick]
                                 [--meshes bunny torus sphere] [--mesh-resolutions 10 24 40 48]

On a shared machine the median suffers from other processes (a parallel step waits for its
slowest thread); the minimum shows what the kernel does undisturbed. Quote both.
"""

from __future__ import annotations

import argparse
import csv
import os
from pathlib import Path

from softbody_server.physics.benchmark import bench_step

RESOLUTIONS = (4, 6, 8, 10, 13, 16, 20, 25, 30, 36, 41, 47)
MESHES = ("bunny", "torus", "sphere")
MESH_RESOLUTIONS = (10, 16, 24, 32, 40, 48)  # the viewer's grid slider goes to 48
BUDGET_MS = 10.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="bench_out", type=Path)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--max-resolution", type=int, default=47)
    ap.add_argument("--integrator", default="semi-implicit-euler")
    ap.add_argument("--precision", default="float32")
    ap.add_argument("--quick", action="store_true", help="resolutions up to 20, 30 steps")
    ap.add_argument("--meshes", nargs="*", default=list(MESHES), metavar="NAME",
                    help="bundled meshes to add (none: blocks only)")  # fmt: skip
    ap.add_argument("--mesh-resolutions", nargs="+", type=int, default=list(MESH_RESOLUTIONS),
                    metavar="N")  # fmt: skip
    ap.add_argument("--no-blocks", action="store_true", help="meshes only")
    args = ap.parse_args()
    top = 20 if args.quick else args.max_resolution
    steps = 30 if args.quick else args.steps
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for neighbours in () if args.no_blocks else (6, 18, 26):
        for n in (r for r in RESOLUTIONS if r <= top):
            r = bench_step(n, neighbours=neighbours, integrator=args.integrator, steps=steps,
                           precision=args.precision)  # fmt: skip
            rows.append(r)
            print(
                f"{neighbours:2d} neighbours {n:3d}^3 {r['particles']:7d} particles "
                f"{r['springs']:8d} springs  median {r['ms_per_step']:8.4f} ms  "
                f"min {r['min_ms']:8.4f} ms",
                flush=True,
            )
    mesh_res = [n for n in args.mesh_resolutions if not args.quick or n <= 24]
    for mesh in args.meshes:
        for n in mesh_res:
            r = bench_step(n, mesh=mesh, integrator=args.integrator, steps=steps,
                           precision=args.precision)  # fmt: skip
            rows.append(r)
            print(
                f"{mesh:>6} resolution {n:3d} {r['particles']:7d} particles "
                f"{r['springs']:8d} springs  median {r['ms_per_step']:8.4f} ms  "
                f"min {r['min_ms']:8.4f} ms  -> {r['ms_per_frame']:7.3f} ms per frame "
                f"({r['substeps']} substeps)",
                flush=True,
            )
    keys = ["body", "neighbours", "resolution", "particles", "springs", "integrator",
            "precision", "threads", "parallel", "effects", "ms_per_step", "min_ms", "p90_ms",
            "compile_ms", "substeps", "ms_per_frame"]  # fmt: skip
    for r in rows:
        r["effects"] = " ".join(r["effects"])
    with open(args.out / "step_time.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    plot(rows, args.out / "step_time.png")
    for n, target in ((13, 0.15), (47, 4.0)):
        hit = [r for r in rows if r["body"] == "block" and r["resolution"] == n]
        hit = [r for r in hit if r["neighbours"] == 26]
        if hit:
            r = hit[0]
            ok = "meets" if r["ms_per_step"] <= target else "MISSES"
            print(
                f"target {n}^3, 26 neighbours <= {target} ms: median {r['ms_per_step']:.4f} ms "
                f"(min {r['min_ms']:.4f}) -> {ok} (load average {os.getloadavg()[0]:.1f})"
            )
    print(f"wrote {args.out / 'step_time.csv'} and {args.out / 'step_time.png'}")
    return 0


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    meshes = sorted({r["body"] for r in rows} - {"block"})
    if meshes:
        fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 4.5))
    else:
        fig, ax = plt.subplots(figsize=(7, 4.5))
    for neighbours, colour in ((6, "tab:green"), (18, "tab:orange"), (26, "tab:red")):
        pts = [r for r in rows if r["body"] == "block" and r["neighbours"] == neighbours]
        x = [r["particles"] for r in pts]
        ax.plot(x, [r["ms_per_step"] for r in pts], "o-", color=colour,
                label=f"{neighbours} neighbours (median)")  # fmt: skip
        ax.plot(x, [r["min_ms"] for r in pts], ":", color=colour, alpha=0.6)
    markers = dict(zip(meshes, "s^vDP", strict=False))
    for mesh in meshes:
        pts = [r for r in rows if r["body"] == mesh]
        ax.plot([r["particles"] for r in pts], [r["ms_per_step"] for r in pts], markers[mesh],
                color="tab:blue", mfc="none", label=f"{mesh} (26 nb., scene effects)")  # fmt: skip
    ax.axhline(BUDGET_MS, color="k", ls="--", label="10 ms step budget")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("particles")
    ax.set_ylabel("ms per step")
    ax.set_title("Semi-implicit Euler step time (dotted: minimum)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    if meshes:
        for mesh in meshes:
            pts = [r for r in rows if r["body"] == mesh]
            ax2.plot([r["resolution"] for r in pts], [r["ms_per_frame"] for r in pts],
                     markers[mesh] + "-", label=mesh)  # fmt: skip
        ax2.axhline(BUDGET_MS, color="k", ls="--", label="10 ms frame (real time)")
        ax2.set_xlabel("grid resolution (cells along the longest side)")
        ax2.set_ylabel("ms per 10 ms frame (substeps x step)")
        ax2.set_title("Bundled meshes, default material, auto substeps")
        ax2.grid(True, alpha=0.3)
        ax2.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
