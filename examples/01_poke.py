"""Poke the default bunny: push the particles near its top down for 0.3 s, then let go.

The push is what a viewer's click does (a force per particle [N] along the view direction).

    python examples/01_poke.py [--quick]
"""

from __future__ import annotations

import sys

import numpy as np

import softbody_server as sb

quick = "--quick" in sys.argv
sim = sb.Simulator(sb.default_scene("bunny", resolution=6 if quick else 10))
sim.step(30)  # land on the floor
rest = np.asarray(sim.positions, np.float64).copy()
size = float(np.ptp(rest, axis=0).max())
top = np.flatnonzero(rest[:, 1] > rest[:, 1].max() - 0.15 * size)
sim.set_local_force(top, (0.0, -2.0, 0.0))  # [N] on each particle
peak = 0.0
for _ in range(30):  # 0.3 s
    sim.step()
    peak = max(peak, float(np.abs(np.asarray(sim.positions) - rest).max()))
sim.clear_local_force()
sim.step(30 if quick else 100)
after = float(np.abs(np.asarray(sim.positions) - rest).max())
print(f"pushed {len(top)} particles: peak dent {100 * peak / size:.1f} % of the size, "
      f"{100 * after / size:.1f} % after letting go")  # fmt: skip
