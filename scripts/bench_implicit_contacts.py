"""implicit-euler (or ``--integrator vbd``) frames with body-body contacts, old code against
new, alternately.

Cases: the bundled ``pile`` and ``fold`` scenes under implicit-euler (pile: k_c = k, explicit
contacts in both; fold: k_c = 2 k, in the solve in the new code), and the two-block stack of
tests/test_implicit_contacts.py (k_c = 50 k). Each round runs every case once with ``--old`` (a
checkout of the old code) on ``PYTHONPATH`` and once with this checkout, in fresh processes
(one numba thread), so both see the same load. A case: warm-up frames, then ``--frames`` frames
each timed (CPU or wall clock); prints the median frame [ms], the substeps of the last frame,
and the ratio old / new of the medians of the per-round medians (> 1: the new code is faster).

    python scripts/bench_implicit_contacts.py --old /work/wt/old-x --rounds 3 --clock cpu
    python scripts/bench_implicit_contacts.py --old /work/wt/old-x --integrator vbd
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
WORKER = r"""
import json, sys, time, tomllib
from pathlib import Path
from softbody_server.physics.simulator import Simulator
from softbody_server.scene import load_scene, parse_scene
case, frames, warm, clock = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
here = Path(sys.argv[5])
integrator = sys.argv[6]
if case == "stack":
    import importlib.util  # the test's scene text, from this checkout (the code: PYTHONPATH's)
    spec = importlib.util.spec_from_file_location("tc", here / "tests" / "test_collisions.py")
    tc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tc)
    COLLIDE, FLOOR, HEAD, block = tc.COLLIDE, tc.FLOOR, tc.HEAD, tc.block
    A = 0.1
    text = (HEAD.format(integrator=integrator) + FLOOR + COLLIDE + "stiffness = 25000.0\n"
            + block(5, 0.4, (0, 0, 0)) + block(5, 0.4, (A / 2, 0.6, A / 2)))
    sim = Simulator(parse_scene(tomllib.loads(text)))
else:
    scene = load_scene(here / "softbody_server" / "scenes" / (case + ".toml"))
    sim = Simulator(scene.with_changes(integrator=integrator))
tick = time.process_time if clock == "cpu" else time.perf_counter
sim.step(warm)
ts = []
for _ in range(frames):
    t0 = tick()
    sim.step(1)
    ts.append(tick() - t0)
ts.sort()
print(json.dumps({"ms": 1e3 * ts[len(ts) // 2], "substeps": sim.substep_count(),
                  "events": len(sim.events)}))
"""


def run(root: Path, case: str, a) -> dict:
    env = dict(os.environ, PYTHONPATH=str(root), NUMBA_NUM_THREADS="1")
    out = subprocess.run([sys.executable, "-c", WORKER, case, str(a.frames), str(a.warm),
                          a.clock, str(HERE), a.integrator], env=env, capture_output=True,
                         text=True, check=True, cwd=root)  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", type=Path, required=True, help="checkout of the old code")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--warm", type=int, default=30)
    ap.add_argument("--clock", choices=("wall", "cpu"), default="cpu")
    ap.add_argument("--cases", default="pile,fold,stack")
    ap.add_argument("--integrator", choices=("implicit-euler", "vbd"), default="implicit-euler")
    a = ap.parse_args()
    cases = a.cases.split(",")
    res = {c: {"old": [], "new": []} for c in cases}
    subs = {}
    for _ in range(a.rounds):
        for c in cases:
            for tag, root in (("old", a.old.resolve()), ("new", HERE)):
                r = run(root, c, a)
                res[c][tag].append(r["ms"])
                subs[(c, tag)] = r["substeps"]
    print(f"{'case':8s} {'old ms':>9s} {'new ms':>9s} {'old/new':>8s}  substeps old/new")
    for c in cases:
        o = statistics.median(res[c]["old"])
        n = statistics.median(res[c]["new"])
        print(f"{c:8s} {o:9.2f} {n:9.2f} {o / n:8.2f}  {subs[(c, 'old')]}/{subs[(c, 'new')]}")


if __name__ == "__main__":
    main()
