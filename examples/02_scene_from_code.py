"""Build a scene in code: a bunny dropped onto a block, with collisions and a sphere obstacle.

The same scene as a TOML file would use ``[[bodies]]``, ``[effects.collisions]`` and
``[[obstacles]]`` (see the README's scene format).

    python examples/02_scene_from_code.py [--quick]
"""

from __future__ import annotations

import sys

import numpy as np

import softbody_server as sb
from softbody_server.scene import parse_scene

quick = "--quick" in sys.argv
scene = parse_scene({
    "name": "bunny on a block",
    "material": {"stiffness": 800.0, "damping": 0.5, "particle_mass": 0.01},
    "bodies": [
        {"block": [6, 3, 6], "size": 0.5, "offset": [-0.25, 0.0, -0.25]},
        {"mesh": "bunny", "resolution": 6 if quick else 10, "size": 0.4,
         "offset": [-0.2, 0.5, -0.2]},
    ],
    "effects": {"gravity": [0.0, -9.81, 0.0], "floor": {"height": 0.0},
                "collisions": {"bodies": True}, "volume": {}},
    "obstacles": [{"shape": "sphere", "centre": [0.6, 0.2, 0.0], "radius": 0.2}],
})  # fmt: skip
sim = sb.Simulator(scene)
sim.step(20 if quick else 150)
x = np.asarray(sim.positions)
block = sim.model.parts[0]
bunny = sim.model.parts[1]
top_of_block = x[block.particle_start : block.particle_start + block.particle_count, 1].max()
bottom_of_bunny = x[bunny.particle_start : bunny.particle_start + bunny.particle_count, 1].min()
print(f"{len(sim.model.parts)} bodies, {sim.model.particle_count} particles, effects "
      f"{sim.describe()['effects']}")  # fmt: skip
print(f"top of the block {top_of_block:.3f} m, bottom of the bunny {bottom_of_bunny:.3f} m")
