"""Drop a soft sphere on the floor (the bundled ``drop`` scene) and watch it come to rest.

python examples/00_drop.py [--quick]
"""

from __future__ import annotations

import sys

import numpy as np

import softbody_server as sb

seconds = 0.3 if "--quick" in sys.argv else 3.0
sim = sb.Simulator(sb.load_scene("drop"))
frames = round(seconds / sim.params.dt)
for i in range(frames):
    sim.step()
    if i % max(frames // 6, 1) == 0 or i == frames - 1:
        x = np.asarray(sim.positions)
        e = sim.energy()
        print(f"t = {sim.time:5.2f} s   lowest point {x[:, 1].min():6.3f} m   "
              f"kinetic {e['kinetic']:.2e} J   integrator {sim.integrator_in_use}")  # fmt: skip
print(f"done: {sim.describe()['particles']} particles, paused={sim.paused}")
