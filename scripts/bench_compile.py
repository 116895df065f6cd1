"""Cold numba compile time of a scene's first steps, per integrator, old against new code.

Each measurement is a fresh process with an empty ``NUMBA_CACHE_DIR`` (a cold cache, as in CI):
it builds a bundled mesh's default scene (``--mesh``, ``--resolution``) with one integrator and
steps it; ``build`` is the Simulator's construction (layout, model, warm-up), ``first`` the first
step, ``compile`` their sum less one warm step, all in process CPU seconds (the compile is
single-threaded; CPU time is what a loaded 2-core machine does not distort) and wall seconds.
With ``--old CHECKOUT`` (repeatable) every round runs each integrator once with each old
checkout and once with this checkout, alternately, and prints the medians and their ratios
(old / new: > 1 means the new code compiles faster).

    python scripts/bench_compile.py [--old /path/to/old ...] [--rounds 3] [--mesh bunny]
        [--resolution 16] [--integrators semi-implicit-euler verlet rk4 implicit-euler]

``--loops``: in one process, the serial fused step (euler, verlet) and acceleration kernels
compiled fresh (the disk cache bypassed) with both spring loops and with the general loop only
(``kernels.springs._block_springs_general``), alternated, a new effect set each round; CPU
seconds and medians (``--resolution`` 8 by default there).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent
INTEGRATORS = ("semi-implicit-euler", "verlet", "rk4", "implicit-euler")
_CHILD = """
import json, sys, time
t0, c0 = time.perf_counter(), time.process_time()
from softbody_server.physics.simulator import Simulator
from softbody_server.scene import default_scene
scene = default_scene(sys.argv[1], resolution=int(sys.argv[2]))
scene.integrator = sys.argv[3]
t1, c1 = time.perf_counter(), time.process_time()
sim = Simulator(scene)
t2, c2 = time.perf_counter(), time.process_time()
sim.step()
t3, c3 = time.perf_counter(), time.process_time()
sim.step()
t4, c4 = time.perf_counter(), time.process_time()
print(json.dumps(dict(import_cpu=c1 - c0, build_cpu=c2 - c1, first_cpu=c3 - c2,
                      warm_cpu=c4 - c3, compile_cpu=c3 - c1 - (c4 - c3),
                      compile_wall=t3 - t1 - (t4 - t3))))
"""


_LOOPS = """
import statistics, sys, time
import numpy as np
from numba.core.caching import NullCache
from softbody_server.physics.kernels import springs as kn
from softbody_server.physics.simulator import Simulator
from softbody_server.physics.solvers.explicit.kernel import explicit_step_kernel
from softbody_server.scene import default_scene
sim = Simulator(default_scene(sys.argv[1], resolution=int(sys.argv[2])))
sim.step()
a, m, s, o = sim._arrays, sim.model, sim.state, sim._spare
assert not a.parallel, "--loops times the serial kernels: take a smaller --resolution"
va = sim.solver._volume_args(a)
got = {}
for r in range(int(sys.argv[3])):
    eff = a.effects._replace(drag=bool(r & 1), clamp=bool(r & 2), gravity=not r & 4)
    for which in ("euler", "verlet", "accel"):
        for general in (False, True) if r % 2 == 0 else (True, False):
            if which == "accel":
                ker = kn.acceleration_kernel(eff, m.dtype.name, False, general)
                args = (s.x, s.v, *m.topology, m.frozen, s.f_ext, a.c, a.scratch,
                        np.zeros_like(s.x))
            else:
                ker = explicit_step_kernel(which, eff, m.dtype.name, False, a.volume is not None,
                                           general)
                args = (s.x, s.v, s.x_prev, *m.topology, m.frozen, s.f_ext, a.c, a.scratch, o.x,
                        o.v, o.x_prev, 0, *va)
            ker._cache = NullCache()
            c0 = time.process_time()
            ker(*args)
            got.setdefault((which, general), []).append(time.process_time() - c0)
            print(f"round {r + 1} {which:6} {'general only' if general else 'both loops'} "
                  f"{got[which, general][-1]:6.2f} s CPU", flush=True)
print("median compile CPU seconds (serial, cold):")
for which in ("euler", "verlet", "accel"):
    b, g = (statistics.median(got[which, x]) for x in (False, True))
    print(f"  {which:6} both loops {b:6.2f}  general only {g:6.2f}  ratio {b / g:.2f}x")
"""


def measure(tree: Path, mesh: str, res: int, integrator: str) -> dict:
    with tempfile.TemporaryDirectory(prefix="numba-bench-compile-") as cache:
        env = dict(os.environ, PYTHONPATH=str(tree), NUMBA_CACHE_DIR=cache)
        out = subprocess.run([sys.executable, "-c", _CHILD, mesh, str(res), integrator],
                             env=env, cwd=tree, capture_output=True, text=True)  # fmt: skip
    if out.returncode != 0:
        raise SystemExit(f"{tree} {integrator}: {out.stderr.strip().splitlines()[-1]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _line(sec: dict) -> str:
    """``name seconds (name/new ratio)`` for every tree, ``new`` last."""
    new = sec["new"]
    return "  ".join(f"{t} {v:6.2f}" + ("" if t == "new" else f" ({v / new:.2f}x)")
                     for t, v in sec.items())  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", type=Path, action="append", default=[],
                    help="checkout of old code (alternated with this one; repeatable)")  # fmt: skip
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--mesh", default="bunny")
    ap.add_argument("--resolution", type=int, help="default 16 (8 with --loops)")
    ap.add_argument("--integrators", nargs="+", default=list(INTEGRATORS))
    ap.add_argument("--loops", action="store_true",
                    help="both spring loops against the general one, serial kernels")  # fmt: skip
    args = ap.parse_args()
    if args.resolution is None:
        args.resolution = 8 if args.loops else 16
    if args.rounds < 1 or args.resolution < 2:
        ap.error("--rounds must be >= 1 and --resolution >= 2")
    if args.loops:
        cmd = [sys.executable, "-c", _LOOPS, args.mesh, str(args.resolution),
               str(max(args.rounds, 2))]  # fmt: skip
        return subprocess.run(cmd, env=dict(os.environ, PYTHONPATH=str(HERE))).returncode
    trees = {p.resolve().name: p.resolve() for p in args.old}
    if len(trees) != len(args.old) or "new" in trees:
        ap.error("--old checkouts need distinct folder names other than 'new'")
    trees["new"] = HERE
    got = {(t, i): [] for t in trees for i in args.integrators}
    for rnd in range(args.rounds):
        for integ in args.integrators:
            for name, tree in trees.items():
                r = measure(tree, args.mesh, args.resolution, integ)
                got[name, integ].append(r)
                print(f"round {rnd + 1} {name:>16} {integ:<20} build {r['build_cpu']:6.2f} s  "
                      f"first step {r['first_cpu']:6.2f} s  compile {r['compile_cpu']:6.2f} s "
                      f"CPU ({r['compile_wall']:6.2f} s wall)", flush=True)  # fmt: skip
    print(f"\nmedian compile CPU seconds ({args.mesh} {args.resolution}, cold cache):")
    tot = dict.fromkeys(trees, 0.0)
    for integ in args.integrators:
        med = {t: statistics.median(r["compile_cpu"] for r in got[t, integ]) for t in trees}
        for t in trees:
            tot[t] += med[t]
        print(f"  {integ:<20} {_line(med)}")
    print(f"  {'sum':<20} {_line(tot)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
