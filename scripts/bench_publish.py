"""The simulation thread's CPU per published frame, old code against new, alternately.

A real :class:`~softbody_server.runtime.loop.SimulationLoop` (not started: this thread is its
simulation thread) on a mesh body, subscribed for what a browser in each render mode asks for
(``mesh``: positions, mesh, energy; ``particles`` / ``cubes``: positions, particle stress,
energy; ``springs``: positions, spring stress, energy). Each sample is one ``Simulator.step``
then one ``_publish``, timed with ``time.thread_time`` (CPU of this thread): the step, the
publish, and (new code) what reading the frame's outputs later costs the reader thread.
Every round runs the old checkout (``--old``, first on ``PYTHONPATH``) and this one in separate
processes, so both see the same load; it prints medians of the per-round medians, old / new.

    NUMBA_NUM_THREADS=1 python scripts/bench_publish.py --old /path/to/old --mesh bunny \\
        --resolution 40 --modes mesh particles --rounds 3
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent
MODES = {
    "mesh": {"positions", "mesh", "energy"},
    "particles": {"positions", "particle_stress", "energy"},
    "cubes": {"positions", "particle_stress", "energy"},
    "springs": {"positions", "spring_stress", "energy"},
}


def worker(mesh: str, resolution: int, mode: str, frames: int) -> dict:
    import numpy as np

    from softbody_server.runtime.builder import default_builder
    from softbody_server.runtime.loop import SimulationLoop

    sim = default_builder(mesh, resolution=resolution)
    sim.warm_up()
    loop = SimulationLoop(sim, log_every=0)
    sub = loop.subscribe(MODES[mode])
    step, publish, read = [], [], []
    for i in range(frames + 10):
        c0 = time.thread_time()
        sim.step()
        c1 = time.thread_time()
        loop._publish(sim)
        c2 = time.thread_time()
        frame, _ = loop._pending
        loop._deliver()
        sub.wait(timeout=1)
        for name in ("energy", "particle_stress", "spring_stress", "mesh_vertices"):
            getattr(frame, name)  # what a viewer reads (new code: computed here)
        c3 = time.thread_time()
        if i >= 10:  # warm
            step.append(c1 - c0)
            publish.append(c2 - c1)
            read.append(c3 - c2)
    med = lambda a: 1e3 * float(np.median(a))  # noqa: E731
    return {"step_ms": med(step), "publish_ms": med(publish), "read_ms": med(read)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", type=Path, required=True, help="checkout of the old code")
    ap.add_argument("--mesh", default="bunny")
    ap.add_argument("--resolution", type=int, default=40)
    ap.add_argument("--modes", nargs="+", default=["mesh", "particles"], choices=sorted(MODES))
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--worker", nargs=4, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        mesh, res, mode, frames = a.worker
        print(json.dumps(worker(mesh, int(res), mode, int(frames))))
        return 0
    for mode in a.modes:
        runs: dict[str, list[dict]] = {"old": [], "new": []}
        for _ in range(a.rounds):
            for name, root in (("old", a.old), ("new", HERE)):
                env = {**os.environ, "PYTHONPATH": str(root)}
                args = [a.mesh, str(a.resolution), mode, str(a.frames)]
                cmd = [sys.executable, __file__, "--old", str(a.old), "--worker", *args]
                out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
                runs[name].append(json.loads(out.stdout.strip().splitlines()[-1]))
        med = {n: {k: statistics.median(r[k] for r in rs) for k in rs[0]} for n, rs in runs.items()}
        o, n = med["old"], med["new"]
        print(f"{a.mesh} resolution {a.resolution}, {mode} mode ({a.rounds} rounds, "
              f"{a.frames} frames, CPU ms, medians):")  # fmt: skip
        for k in ("step_ms", "publish_ms", "read_ms"):
            print(f"  {k:11s} old {o[k]:7.3f}  new {n[k]:7.3f}  old/new {o[k] / n[k]:6.2f}")
        so, sn = o["step_ms"] + o["publish_ms"], n["step_ms"] + n["publish_ms"]
        print(f"  sim thread  old {so:7.3f}  new {sn:7.3f}  old/new {so / sn:6.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
