"""What bounds a mesh body's spring loops: runs, loop lanes per spring term, per particle order.

For each bundled mesh at each resolution (the viewer's build, 26 neighbours) this prints the
explicit kernels' constant-offset group runs (``physics/layout.py``) of the model as built, and
of the same lattice in each of the six lexicographic axis orders: the number of runs (each has a
fixed cost in the loop) and the loop lanes per spring term (3 lanes per run particle, widened to
16-lane vectors, over 2 x springs; a full block has about 1.1, and no order of a lattice of 27
lanes per particle goes below ``27 P / 2 S``).

    python scripts/layout_stats.py [--meshes bunny torus sphere] [--resolutions 24 40 48]
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np

from softbody_server.physics.benchmark import mesh_scene
from softbody_server.physics.kernels.springs import BLOCK
from softbody_server.physics.layout import build_group_runs, slot_groups
from softbody_server.physics.simulator import Simulator


def runs_of_order(model, perm: np.ndarray) -> tuple[int, float]:
    """Runs and lanes per spring term of ``model``'s lattice renumbered so that new particle
    ``q`` is old ``perm[q]``."""
    P = model.particle_count
    inv = np.empty(P, np.int64)
    inv[perm] = np.arange(P)
    nbr = inv[model.slot_neighbour[:, perm]].astype(np.int32)
    ids = np.arange(P)
    off = np.zeros(len(nbr), np.int64)
    for k, row in enumerate(nbr):
        d = row[row != ids] - ids[row != ids]
        if d.size:
            vals, counts = np.unique(d, return_counts=True)
            off[k] = vals[np.argmax(counts)]
    _, runs = build_group_runs(nbr, slot_groups(model.slot_directions, off), BLOCK)
    return len(runs), 3 * int(runs[:, 1].sum()) / (2 * model.spring_count)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", nargs="+", default=["bunny", "torus", "sphere"])
    ap.add_argument("--resolutions", type=int, nargs="+", default=[24, 40, 48])
    args = ap.parse_args()
    for mesh, res in itertools.product(args.meshes, args.resolutions):
        m = Simulator(mesh_scene(mesh, res, volume=False)).model
        lanes = 3 * int(m.runs[:, 1].sum()) / (2 * m.spring_count)
        print(f"{mesh} {res}: {m.particle_count} particles, {m.spring_count} springs, as built "
              f"{len(m.runs)} runs, {lanes:.3f} lanes per term (at least "
              f"{27 * m.particle_count / (2 * m.spring_count):.3f})")  # fmt: skip
        g = m.particle_grid.astype(np.int64)
        for axes in itertools.permutations(range(3)):
            perm = np.lexsort(tuple(g[:, a] for a in reversed(axes)))
            n, lt = runs_of_order(m, perm)
            print(f"  axes {axes} (slowest first): {n} runs, {lt:.3f} lanes per term")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
