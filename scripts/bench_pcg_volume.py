"""Solve time of the implicit-euler PCGs with the volume term: serial per-spring vs slot-table.

A block of ``n^3`` particles (26 neighbours, k = 500 N/m, 10 g, ``[effects.volume]`` at the
default kappa) mirrored through a plane (every cell inverted), two frames into its recovery; the
step's system is then solved repeatedly from a cold start (dv = 0) by the dispatch's two solve
functions (each call includes ``volume_jacobians``): the serial per-spring PCG and the parallel
slot-table PCG, alternately, at each thread count. Prints the median wall and CPU time per solve,
the iterations, and the ratio serial / parallel (> 1: the slot-table PCG is faster); and the
slot-table PCG's time per iteration with and without the term's two passes.

    PYTHONPATH=$PWD python scripts/bench_pcg_volume.py --sizes 16 24 --threads 1 2 --rounds 7
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numba
import numpy as np

SCENE = """
name = "bench_pcg_volume"
[simulation]
integrator = "implicit-euler"
dt = 0.01
substeps = 1
precision = "float64"
[material]
stiffness = 500.0
damping = 0.5
particle_mass = 0.01
[[bodies]]
block = [{n}, {n}, {n}]
size = 0.4
neighbours = 26
offset = [0.0, 1.0, 0.0]
[effects]
gravity = [0.0, 0.0, 0.0]
spring_damping = true
[effects.volume]
stiffness = 0.0
"""


def _system(n: int):
    """``(solver, arrays, args)``: the mirrored ``n^3`` block's step system after two frames."""
    from softbody_server.physics.simulator import Simulator
    from softbody_server.scene import load_scene

    path = Path(tempfile.mkdtemp()) / "scene.toml"
    path.write_text(SCENE.format(n=n))
    sim = Simulator(load_scene(path))
    x = np.asarray(sim.model.rest_positions, np.float64).copy()
    x[:, 1] = 2 * x[:, 1].mean() - x[:, 1]
    sim.set_state(positions=x, velocities=np.zeros_like(x))
    sim.step(2)
    return sim


def _solve_fn(sim, parallel: bool, volume: bool = True):
    """The dispatch's solve function, forced onto one path (``volume=False``: the same system
    without the term's matrix part, for its cost per iteration)."""
    from softbody_server.physics.solvers.implicit_euler import solver
    from softbody_server.physics.solvers.implicit_euler.solver import ImplicitEuler

    saved = solver.IMPLICIT_PARALLEL_THREADS
    solver.IMPLICIT_PARALLEL_THREADS = 1 if parallel else 1 << 30
    a = sim._arrays
    a.parallel = parallel
    if not volume:
        a = dataclasses.replace(a, terms=tuple(t for t in a.terms if t.kind != "volume"))
    try:
        return (sim.solver if volume else ImplicitEuler(sim.model))._solve_fn(a)
    finally:
        solver.IMPLICIT_PARALLEL_THREADS = saved


def _time(solve, sim) -> tuple[float, float, int]:
    """``(wall s, cpu s, iterations)`` of one cold-start solve of the solver's last system."""
    x64, v64, f64, dv, D, R, Z, Pd, AP, free = [w.copy() for w in sim.solver.work]
    a = sim._arrays
    from softbody_server.physics.kernels import springs as kn

    mass = 1.0 / float(a.c[kn.C_INV_M])
    b = float(a.c[kn.C_B])
    dv.fill(0.0)
    t0, c0 = time.perf_counter(), time.process_time()
    it = solve(x64, v64, f64, free, mass, 0.01, b, 0.0, dv, D, R, Z, Pd, AP)
    return time.perf_counter() - t0, time.process_time() - c0, it


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[16, 24])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args()
    for n in args.sizes:
        sim = _system(n)
        fns = {"serial": _solve_fn(sim, False), "slot": _solve_fn(sim, True),
               "slot_novol": _solve_fn(sim, True, False)}  # fmt: skip
        for t in args.threads:
            numba.set_num_threads(t)
            for fn in fns.values():
                _time(fn, sim)  # compile / warm
            res = {name: [] for name in fns}
            for _ in range(args.rounds):
                for name, fn in fns.items():
                    res[name].append(_time(fn, sim))
            med = {k: [statistics.median(r[i] for r in v) for i in range(3)]
                   for k, v in res.items()}  # fmt: skip
            s, p = med["serial"], med["slot"]
            print(f"n={n:3d}^3 threads={t}: serial per-spring {1e3 * s[0]:8.2f} ms wall "
                  f"{1e3 * s[1]:8.2f} ms cpu ({int(s[2])} it) | slot-table {1e3 * p[0]:8.2f} ms "
                  f"wall {1e3 * p[1]:8.2f} ms cpu ({int(p[2])} it) | serial/slot wall "
                  f"{s[0] / p[0]:.2f}", flush=True)  # fmt: skip
            q = med["slot_novol"]
            print(
                f"    slot-table per iteration: {1e3 * p[0] / p[2]:.2f} ms with the term, "
                f"{1e3 * q[0] / q[2]:.2f} ms without ({int(q[2])} it; wall)",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
