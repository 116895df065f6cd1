"""Effects on/off: springs only against each effect alone and all effects together.

A full N^3 block (default 13^3 and 30^3, 26 neighbours, semi-implicit Euler, float32). Shows that
a disabled effect costs nothing: "declared, all off" (a scene that names every effect with a zero
value) runs the same compiled kernel as "springs only" and gives bit-identical results.

Writes ``effects.csv`` and ``effects.png`` to ``--out`` (default ``bench_out/``).

    python scripts/bench_effects.py [--out bench_out] [--resolutions 13 30] [--steps 200]
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from softbody_server.physics.benchmark import bench_effects


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="bench_out", type=Path)
    ap.add_argument("--resolutions", type=int, nargs="+", default=[13, 30])
    ap.add_argument("--neighbours", type=int, default=26)
    ap.add_argument("--steps", type=int, default=200)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for n in args.resolutions:
        res = bench_effects(n, neighbours=args.neighbours, steps=args.steps)
        base = res[0]["ms_per_step"]
        for r in res:
            r["resolution"] = n
            r["ratio"] = r["ms_per_step"] / base
            r["effects"] = " ".join(r["effects"])
            print(f"{n:3d}^3 {r['configuration']:<20} median {r['ms_per_step']:8.4f} ms "
                  f"(min {r['min_ms']:8.4f})  x{r['ratio']:.2f}", flush=True)  # fmt: skip
        rows += res
    keys = ["resolution", "particles", "springs", "configuration", "effects", "ms_per_step",
            "min_ms", "p90_ms", "ratio"]  # fmt: skip
    with open(args.out / "effects.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    plot(rows, args.resolutions, args.out / "effects.png")
    print(f"wrote {args.out / 'effects.csv'} and {args.out / 'effects.png'}")
    return 0


def plot(rows, resolutions, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(resolutions), figsize=(6 * len(resolutions), 4.5))
    axes = [axes] if len(resolutions) == 1 else axes
    for ax, n in zip(axes, resolutions, strict=True):
        pts = [r for r in rows if r["resolution"] == n]
        names = [r["configuration"] for r in pts]
        ax.barh(names, [r["min_ms"] for r in pts], color="tab:blue", label="min")
        ax.barh(names, [r["ms_per_step"] - r["min_ms"] for r in pts],
                left=[r["min_ms"] for r in pts], color="tab:blue", alpha=0.3,
                label="median")  # fmt: skip
        ax.invert_yaxis()
        ax.set_xlabel("ms per step")
        ax.set_title(f"{n}^3 block, {pts[0]['particles']} particles")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
