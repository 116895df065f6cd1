"""Reset and reload stall of the bunny (issue 9): median wall time of ``Simulator.reset()`` and of a
full rebuild (``Simulator(scene)``: voxelise, lattice, model, warm caches) at a resolution.

    python scripts/bench_reset.py [--resolution 30] [--repeat 5]

Compare two checkouts by running it from each (alternately, on the same machine).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from softbody_server.physics import Simulator  # noqa: E402
from softbody_server.scene import default_scene  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=int, default=30)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    scene = default_scene("bunny", resolution=args.resolution)
    t0 = time.perf_counter()
    sim = Simulator(scene)
    first = time.perf_counter() - t0
    sim.step(3)
    resets, reloads = [], []
    for _ in range(args.repeat):
        sim.step(2)
        t = time.perf_counter()
        sim.reset()
        resets.append(time.perf_counter() - t)
    for _ in range(args.repeat):
        t = time.perf_counter()
        Simulator(scene)
        reloads.append(time.perf_counter() - t)
    print(
        f"bunny resolution {args.resolution}: {sim.model.particle_count} particles; first build "
        f"{first:.2f} s; reset median {1e3 * statistics.median(resets):.1f} ms; reload (rebuild) "
        f"median {1e3 * statistics.median(reloads):.1f} ms"
    )


if __name__ == "__main__":
    main()
