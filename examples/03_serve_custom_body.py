"""Serve your own simulator to browsers: a block hanging from its top layer, pushed by wind.

Opens the viewer on http://127.0.0.1:8080 (``--port``); ``--quick`` serves for one second on a
free port and stops (the tests run it so).

    python examples/03_serve_custom_body.py [--quick] [--port 8080]
"""

from __future__ import annotations

import sys
import time

import numpy as np

import softbody_server as sb
from softbody_server.runtime.loop import SimulationLoop
from softbody_server.server.viewer import ViewerApp

quick = "--quick" in sys.argv
port = 0 if quick else int(sys.argv[sys.argv.index("--port") + 1]) if "--port" in sys.argv else 8080

b = sb.ModelBuilder()
b.add_block((6, 6, 6), spacing=0.06, offset=(0.0, 0.6, 0.0))
top = np.asarray(b.rest_positions)[:, 1] >= np.asarray(b.rest_positions)[:, 1].max() - 1e-9
b.pin(top)
params = sb.Params(gravity=(0.0, -9.81, 0.0), stiffness=600.0, damping=0.5, volume=True)
sim = sb.Simulator(model=b.finalize("float32"), params=params, skin=b.skin())
sim.set_global_force((0.002, 0.0, 0.0))  # [N] per particle: a light wind
sim.warm_up()

loop = SimulationLoop(sim, log_every=0)
app = ViewerApp(loop, port=port, source="hanging block", resolution=6)
loop.start()
print(f"serving on http://127.0.0.1:{app.port} (Ctrl-C stops)", flush=True)
try:
    t0 = time.monotonic()
    while not quick or time.monotonic() - t0 < 1.0:
        time.sleep(0.1)
except KeyboardInterrupt:
    pass
finally:
    app.stop()
    loop.stop()
print(f"stopped after {sim.time:.2f} s of simulated time")
