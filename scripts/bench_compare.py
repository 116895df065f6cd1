"""Old against new code, alternately: ``softbody bench step`` cases run in separate processes.

Each case is a ``bench step`` argument string; every round runs it once with ``--old`` (a checkout
of the old code) first on ``PYTHONPATH`` and once with this checkout, so both see the same load.
Prints the median of the per-round medians and the minimum of the minima, and their ratios
(old / new: > 1 means the new code is faster). A checkout whose CLI lacks ``--mesh`` or the effect
flags gets the case through this checkout's ``physics.benchmark.bench_step`` run on its package.

    python scripts/bench_compare.py --old /path/to/old --rounds 3 \\
        "--mesh bunny --resolution 40" "--resolution 47" "--resolution 13 --threads 1"
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent
_VIA_MODULE = """
import argparse, importlib.util, json, sys
ap = argparse.ArgumentParser()
ap.add_argument("--mesh"); ap.add_argument("--resolution", type=int, default=13)
ap.add_argument("--steps", type=int, default=100); ap.add_argument("--neighbours", type=int,
default=26)
ap.add_argument("--threads", type=int)
for f in ("damping", "gravity", "floor"):
    ap.add_argument("--" + f, action=argparse.BooleanOptionalAction, default=None)
a = ap.parse_args(sys.argv[2:])
if a.threads:
    import numba
    from softbody_server.physics.kernels import threads
    numba.set_num_threads(a.threads)
    threads.ADAPTIVE_THREADS = False
spec = importlib.util.spec_from_file_location("nb", sys.argv[1])
nb = importlib.util.module_from_spec(spec); spec.loader.exec_module(nb)
print(json.dumps(nb.bench_step(a.resolution, mesh=a.mesh, steps=a.steps, neighbours=a.neighbours,
                               damping=a.damping, gravity=a.gravity, floor=a.floor)))
"""


def _run(tree: Path, case: list[str], steps: int, via_module: bool) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    if via_module:
        bench = HERE / "softbody_server" / "physics" / "benchmark.py"
        cmd = [sys.executable, "-c", _VIA_MODULE, str(bench), *case, "--steps", str(steps)]
    else:
        cmd = [sys.executable, "-m", "softbody_server", "bench", "step", *case,
               "--steps", str(steps), "--json"]  # fmt: skip
    out = subprocess.run(cmd, env=env, cwd=tree, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", type=Path, required=True, help="checkout of the old code")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("cases", nargs="+", help='bench step arguments, e.g. "--resolution 47"')
    args = ap.parse_args()
    help_text = subprocess.run(
        [sys.executable, "-m", "softbody_server", "bench", "step", "--help"],
        env=dict(os.environ, PYTHONPATH=str(args.old)), cwd=args.old, capture_output=True,
        text=True,
    ).stdout  # fmt: skip
    for text in args.cases:
        case = text.split()
        old_lacks = any(a.split("=")[0] not in help_text for a in case if a.startswith("--"))
        res = {"old": [], "new": []}
        for _ in range(args.rounds):
            res["old"].append(_run(args.old, case, args.steps, old_lacks))
            res["new"].append(_run(HERE, case, args.steps, False))
        med = {k: statistics.median(r["ms_per_step"] for r in v) for k, v in res.items()}
        low = {k: min(r["min_ms"] for r in v) for k, v in res.items()}
        r = res["new"][0]
        sub = r["substeps"]
        print(f"{text:<40} {r['particles']:7d} particles {r['springs']:8d} springs | median "
              f"old {med['old']:.4f} new {med['new']:.4f} ms ({med['old'] / med['new']:.2f}x) | "
              f"min old {low['old']:.4f} new {low['new']:.4f} ms ({low['old'] / low['new']:.2f}x)"
              f" | new ms per frame {med['new'] * sub:.2f} (min {low['new'] * sub:.2f}, "
              f"{sub} substeps)", flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
