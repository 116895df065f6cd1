"""The browser viewer's CPU time to apply one frame to its scene nodes, in-process.

Less sensitive to a busy machine than ``bench_server.py``: the thread CPU time of the one call
that writes a frame into viser's nodes, over the same 39 frames of a pushed 30k-vertex torus,
5 times. For comparing two versions of the viewer, run it alternately from each checkout's root::

    python scripts/bench_viewer_apply.py mesh     # or particles, springs, cubes

Prints one JSON line with the median [ms]. Uses the tests' raw viser client (a connected client
makes viser serialise for real). Works against ``softbody_server.server.viewer`` and, for
comparisons with older checkouts, the former ``server.app`` module.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path[:0] = ["scripts", "tests"]


def _loop_api():
    """``(SimulationLoop, push(loop, force), step(loop))`` for the runtime package or the old
    ``server.loop`` helpers."""
    try:
        from softbody_server.runtime import commands
        from softbody_server.runtime.loop import SimulationLoop

        def push(loop, force):
            return loop.send(commands.SetGlobalForce(force))

        def step(loop):
            return loop.send(commands.StepOnce())

    except ImportError:
        from softbody_server.server.loop import SimulationLoop

        def push(loop, force):
            return loop.set_global_force(force)

        def step(loop):
            return loop.step_once()

    return SimulationLoop, push, step


def main() -> int:
    from bench_server import make_torus
    from live import wait_for
    from test_server_app import RawClient

    from softbody_server.physics.simulator import Simulator

    try:
        from softbody_server.runtime.builder import warm_up
        from softbody_server.server.viewer import ViewerApp
    except ImportError:  # an older checkout
        from softbody_server.server.app import ViewerApp, warm_up

    mode = sys.argv[1] if len(sys.argv) > 1 else "mesh"
    SimulationLoop, push, step = _loop_api()
    mesh = make_torus(Path(tempfile.mkdtemp()) / "torus.ply", 30000)
    sim = Simulator.from_mesh(str(mesh), resolution=16)
    warm_up(sim)
    sim.paused = True
    loop = SimulationLoop(sim, log_every=0).start()
    wait_for(lambda: loop.stats.paused)
    app = ViewerApp(loop, port=0, source="torus", resolution=16, render_mode=mode)
    client = RawClient(app.port)
    sub = loop.subscribe({"positions", "mesh", "particle_stress", "spring_stress", "energy"})
    push(loop, np.array([0.0, 3.0, 0.5])).result(10)
    frames = []
    while len(frames) < 40:
        step(loop).result(10)
        frame = sub.wait(10)
        while frames and frame.sim_time <= frames[-1].sim_time:
            frame = sub.wait(10)
        _ = frame.mesh_vertices  # embedded here, not in the timed part
        frames.append(frame)
    app._stop.set()  # from here on this thread applies the frames, not the streamer
    app._thread.join(3)
    app._apply_frame(frames[0])  # the rebuild
    times = []
    for _ in range(5):
        for frame in frames[1:]:
            t0 = time.thread_time()
            app._apply_frame(frame)
            times.append(1e3 * (time.thread_time() - t0))
    result = {"mode": mode, "apply_cpu_ms_median": float(np.median(times)), "n": len(times)}
    print(json.dumps(result))
    client.close()
    app.server.stop()
    loop.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
