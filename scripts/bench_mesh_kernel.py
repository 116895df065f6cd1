"""A mesh body's fused step against a full block's, per spring, and layout variants of the mesh.

Times the explicit solvers' fused kernel alone (one thread, two substeps a launch, no Python
around it, as ``scripts/bench_runs.py``) on a bundled mesh as the viewer builds it without the
volume term, and on the full block with the same effects (damping, gravity, floor), and prints
the mesh's cost per spring over the block's (issue 15 asks for at most 1.3). The mesh is also
stepped with its group runs rearranged, each compared bit for bit with the layout as built:

- ``sorted``: each (block, group) pair's runs by loop length (the loop exit predicted better);
- ``along``: runs in their order along the block (the layout before ``build_group_runs`` stored
  them as 0, 2, 4, ..., 1, 3, ..., which keeps runs that overlap where they were widened apart:
  no store-to-load forwarding from the previous run);
- ``cut32``: every run cut into loops of at most 32 lanes (more runs, the same lanes: the
  slope is the fixed cost of a run).

    python scripts/bench_mesh_kernel.py [--mesh bunny] [--resolution 40] [--block 24]
        [--repeat 300] [--rounds 3]
"""

from __future__ import annotations

import argparse

import numba
import numpy as np
from bench_runs import time_step  # scripts/ is on sys.path when this script runs

from softbody_server.physics.benchmark import GRAVITY, block_scene, mesh_scene
from softbody_server.physics.kernels import threads
from softbody_server.physics.layout import cut_group_runs
from softbody_server.physics.simulator import Simulator
from softbody_server.scene import Effects, Floor


def perturb(sim: Simulator) -> Simulator:
    """A moving, deformed state, so that every spring and its damping do work."""
    rng = np.random.default_rng(1)
    sim.state.x[:] += rng.normal(0, 0.003, sim.state.x.shape)
    sim.state.v[:] = rng.normal(0, 0.2, sim.state.v.shape)
    return sim


def reordered(model, order) -> tuple:
    """The model's topology with each (block, group) pair's runs in ``order(runs of the pair)``."""
    ptr, runs = model.run_ptr, model.runs.copy()
    for pair in range(len(ptr) - 1):
        a, z = ptr[pair], ptr[pair + 1]
        runs[a:z] = model.runs[a:z][order(model.runs[a:z])]
    return (ptr, runs, *model.topology[2:])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", default="bunny")
    ap.add_argument("--resolution", type=int, default=40)
    ap.add_argument("--block", type=int, default=24)
    ap.add_argument("--repeat", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    numba.set_num_threads(1)
    threads.ADAPTIVE_THREADS = False
    mesh = perturb(Simulator(mesh_scene(args.mesh, args.resolution, volume=False)))
    eff = Effects(gravity=GRAVITY, spring_damping=True, floor=Floor())
    block = perturb(Simulator(block_scene(args.block, effects=eff)))
    m = mesh.model
    variants = {
        "as built": m.topology,
        "sorted": reordered(m, lambda r: np.argsort(r[:, 1], kind="stable")),
        "along": reordered(m, lambda r: np.argsort(r[:, 2], kind="stable")),
        "cut32": (*cut_group_runs(m.run_ptr, m.runs, 32), *m.topology[2:]),
    }
    times = {name: [] for name in [*variants, "block"]}
    outs = {}
    for _ in range(args.rounds):
        for name, top in variants.items():
            outs[name] = []
            times[name].append(time_step(mesh, top, args.repeat, outs[name]))
        times["block"].append(time_step(block, block.model.topology, args.repeat))
    kb = min(times["block"]) / block.model.spring_count
    print(f"block {args.block}^3 + floor: {block.model.spring_count} springs, "
          f"{len(block.model.runs)} runs, {min(times['block']):.4f} ms per substep")  # fmt: skip
    for name, top in variants.items():
        t = min(times[name])
        same = all(map(np.array_equal, outs[name], outs["as built"]))
        print(f"{args.mesh} {args.resolution} {name:9s}: {m.spring_count} springs, "
              f"{len(top[1])} runs, {t:.4f} ms per substep, {t / m.spring_count / kb:.3f}x "
              f"the block per spring, bit-identical: {same}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
