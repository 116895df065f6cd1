"""What one constant-offset run costs: a full block's step with its loops cut into runs of W.

A mesh body's spring loops are constant-offset runs of slot groups (``physics/layout.py``),
16-64 particles long; a full block's are whole blocks of 256. This script takes a full block
(same springs, same arithmetic), cuts its runs into pieces of ``W`` particles, then times the
fused explicit step (one thread, the kernel alone, no Python around it). The work per spring is
the same for every ``W``; what changes is the number of loops, so the slope of time against the
number of runs is the fixed cost of one run (loop set-up, the mispredicted loop exit; before the
kernel declared its arrays non-aliasing, also LLVM's run-time overlap test).

    python scripts/bench_runs.py [--resolution 24] [--widths 16 32 48 64 128] [--repeat 200]
"""

from __future__ import annotations

import argparse
import time

import numba
import numpy as np

from softbody_server.physics.benchmark import block_scene
from softbody_server.physics.kernels import springs as kn
from softbody_server.physics.kernels import threads
from softbody_server.physics.layout import cut_group_runs
from softbody_server.physics.simulator import Simulator
from softbody_server.physics.solvers.explicit.kernel import explicit_step_kernel


def time_step(sim: Simulator, topology: tuple, repeat: int, outputs: list | None = None) -> float:
    """Minimum ms per substep of the fused kernel (two substeps a launch) on ``topology``, from
    the simulator's state; ``outputs``: the positions and velocities it wrote are appended."""
    a, m, s = sim._arrays, sim.model, sim.state
    a.c[kn.C_H] = 0.5 * sim.critical_step()
    ker = explicit_step_kernel("euler", a.effects, m.dtype.name, a.parallel)
    X, V, Xp = s.x.copy(), s.v.copy(), s.x_prev.copy()
    Xo, Vo, Xpo = X.copy(), V.copy(), Xp.copy()
    va = sim.solver._volume_args(a)  # placeholders: a block scene has no volume term
    args = (X, V, Xp, *topology, m.frozen, s.f_ext, a.c, a.scratch, Xo, Vo, Xpo, 2, *va)
    ker(*args)
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        ker(*args)
        best = min(best, time.perf_counter() - t0)
    if outputs is not None:
        outputs += [Xo, Vo]
    return 1e3 * best / 2


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=int, default=24)
    ap.add_argument("--widths", type=int, nargs="+", default=[16, 32, 48, 64, 128])
    ap.add_argument("--repeat", type=int, default=200)
    args = ap.parse_args()
    numba.set_num_threads(1)
    threads.ADAPTIVE_THREADS = False
    sim = Simulator(block_scene(args.resolution))
    m = sim.model
    base = time_step(sim, m.topology, args.repeat)
    print(f"block {args.resolution}^3, {m.spring_count} springs: {base:.3f} ms per substep "
          f"(whole-block loops)")  # fmt: skip
    points = []
    for w in args.widths:
        ptr, runs = cut_group_runs(m.run_ptr, m.runs, w)
        top = (ptr, runs, *m.topology[2:])
        ms = time_step(sim, top, args.repeat)
        points.append((len(runs), ms))
        print(f"runs of {w:4d}: {len(runs):6d} runs, {ms:.3f} ms per substep")
    n, t = np.array(points).T
    slope = np.polyfit(n, t, 1)[0] if len(points) > 1 else float("nan")
    print(f"fixed cost of one run: {1e6 * slope:.1f} ns (least squares over the widths)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
