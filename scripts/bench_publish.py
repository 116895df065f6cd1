"""The simulation thread's and the process's CPU per published frame, old code against new.

A real :class:`~softbody_server.runtime.loop.SimulationLoop` (not started: this thread is its
simulation thread) on a mesh body, subscribed for what a browser in each render mode asks for
(``mesh``: positions, mesh, energy; ``particles`` / ``cubes``: positions, particle stress,
energy; ``springs``: positions, spring stress, energy). Each sample is one frame at the server's
rates: ``publish_every`` steps (2: 100 Hz physics, 50 Hz frames) then one ``_publish``, timed
with ``time.thread_time``; then what the browser's streamer reads from the frame (the mesh or
the stresses, :data:`READS`) and, every :data:`WINDOW` frames, the stats plot's
``history()[-300:]``, which (new code) evaluates the plot's energies. Printed per frame, medians
of the per-round figures: ``step_ms``, ``publish_ms``, ``sim_ms`` (the two, the simulation
thread's CPU), ``read_ms`` (the reader's, a mean: the plot's energies come in bursts),
``outputs_ms`` (publish + read, a mean: the outputs' whole cost, without the step's noise) and
``process_ms`` (the whole process's CPU over the frames, ``time.process_time``: with
``NUMBA_NUM_THREADS=1`` everything a server does with the frame except sending it). Every round
runs the old checkout (``--old``, first on ``PYTHONPATH``) and this one in separate processes,
alternately, so both see the same load.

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


#: what a browser's view reads from each frame (its nodes; ``views.py``): not the energy,
#: which only its stats plot shows, through ``loop.history()``
READS = {
    "mesh": ("mesh_vertices",),
    "particles": ("particle_stress",),
    "cubes": ("particle_stress",),
    "springs": ("spring_stress",),
}
#: frames per stats window: the panel reads ``history()[-300:]`` about twice a second (50 Hz)
WINDOW = 25


def worker(mesh: str, resolution: int, mode: str, frames: int) -> dict:
    import numpy as np

    from softbody_server.runtime.builder import default_builder
    from softbody_server.runtime.loop import SimulationLoop

    sim = default_builder(mesh, resolution=resolution)
    sim.warm_up()
    loop = SimulationLoop(sim, log_every=0)  # the server's rates: 100 Hz physics, 50 Hz frames
    sub = loop.subscribe(MODES[mode])
    step, publish, read = [], [], []
    warm = 2 * WINDOW
    p0 = 0.0
    for i in range(frames + warm):
        if i == warm:
            p0 = time.process_time()
        c0 = time.thread_time()
        for _ in range(loop.publish_every):
            sim.step()
        c1 = time.thread_time()
        loop._publish(sim)
        c2 = time.thread_time()
        frame, _ = loop._pending
        loop._deliver()
        sub.wait(timeout=1)
        for name in READS[mode]:
            getattr(frame, name)  # what the view reads (new code: computed here)
        if i % WINDOW == WINDOW - 1:
            loop.history()[-300:]  # the stats plot (new code: the plot's energies)
        c3 = time.thread_time()
        if i >= warm:
            step.append(c1 - c0)
            publish.append(c2 - c1)
            read.append(c3 - c2)
    process = time.process_time() - p0
    med = lambda a: 1e3 * float(np.median(a))  # noqa: E731
    return {
        "step_ms": med(step),
        "publish_ms": med(publish),
        "read_ms": 1e3 * float(np.mean(read)),  # mean: the plot's energies come in bursts
        "sim_ms": med(np.add(step, publish)),
        # what the frame's outputs cost, wherever computed (the step's noise left out: both
        # checkouts run the same step)
        "outputs_ms": 1e3 * float(np.mean(np.add(publish, read))),
        "process_ms": 1e3 * process / frames,
    }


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
        for k in ("step_ms", "publish_ms", "read_ms", "sim_ms", "outputs_ms", "process_ms"):
            print(f"  {k:11s} old {o[k]:7.3f}  new {n[k]:7.3f}  old/new {o[k] / n[k]:6.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
