"""Bit-identity of the implicit solver's PCG kernels against another checkout's.

Loads the old checkout's kernel module from its file (``physics/kernels.py`` before the solvers
moved into packages, ``physics/solvers/implicit_euler/kernels.py`` after), builds the linear
system of an implicit-euler step of two bundled scenes with this checkout, and compares every
output array and the iteration count of ``be_solver`` (serial and parallel variants) and
``be_solve_springs`` with ``np.array_equal``. The goldens cover only the serial per-spring solve
(the parallel one runs from 8 threads), hence this check.

    PYTHONPATH=$PWD python scripts/check_pcg_identical.py --old /path/to/old/checkout
"""

from __future__ import annotations

import argparse
import importlib.util
import inspect
import sys
from pathlib import Path

import numpy as np


def _old_module(root: Path):
    for rel in ("softbody_server/physics/solvers/implicit_euler/kernels.py",
                "softbody_server/physics/kernels.py"):  # fmt: skip
        path = root / rel
        if path.is_file():
            spec = importlib.util.spec_from_file_location("old_pcg_kernels", path)
            module = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(module)
            return module
    raise SystemExit(f"{root}: no PCG kernel module found")


KERNELS = ("be_solver serial", "be_solver parallel", "be_solve_springs")


def _empty_terms(fn) -> list:
    """The empty tables of the terms a kernel's signature has (none in the oldest kernels): the
    volume term's ``vcells, Gv, W`` (and ``vpc, vT`` of the slot-table PCG) and the contacts'
    ``csurf, crs, ccnt, cnbr, NC, CC``, so one script compares checkouts from before and after
    each was added."""
    params = inspect.signature(getattr(fn, "py_func", fn)).parameters
    extra = []
    if "vcells" in params:
        extra += [np.zeros((0, 8), np.int32), np.zeros((0, 8, 3)), np.zeros(0)]
    if "vpc" in params:  # the slot-table PCG's per-corner map and cell scalars
        extra += [np.zeros((0, 0), np.int32), np.zeros(0)]
    if "csurf" in params:
        from softbody_server.physics.solvers.implicit_euler.pairs import empty_table

        extra += list(empty_table())
    return extra


def _solve(mod, name: str, system) -> tuple:
    """``(iterations, outputs)`` of kernel ``name`` of module ``mod`` on ``system``."""
    x64, V, F, topo, free, k, b, mass, h, drag, m = system
    S = m.spring_count
    w = [np.zeros_like(x64) for _ in range(6)]
    if name == "be_solve_springs":
        w += [np.zeros((S, 3)), np.zeros(S), np.zeros(S)]
        it = mod.be_solve_springs(x64, V, F, m.springs, m.rest_length, m.stiffness_scale, free,
                                  k, b, mass, h, drag, 1e-6, 500, *w,
                                  *_empty_terms(mod.be_solve_springs))  # fmt: skip
    else:
        solve = mod.be_solver(name.endswith("parallel"))
        it = solve(x64, V, F, *topo, free, k, b, mass, h, drag, 1e-6, 500, *w,
                   *_empty_terms(solve))  # fmt: skip
    return it, w


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", type=Path, required=True, help="checkout of the old code")
    args = ap.parse_args()
    from softbody_server.physics.simulator import Simulator
    from softbody_server.physics.solvers.implicit_euler import kernels as new
    from softbody_server.scene import load_scene

    old = _old_module(args.old)
    ok = True
    for scene in ("stiff_block", "drape"):
        sim = Simulator(load_scene(scene).with_changes(integrator="implicit-euler"))
        sim.step(3)
        x64, v64, f64, _dv, _D, _R, _Z, _Pd, _AP, free = sim.solver.work
        m = sim.model
        rng = np.random.default_rng(1)
        V = v64 + 1e-3 * rng.standard_normal(v64.shape)
        F = f64 + 1e-3 * rng.standard_normal(f64.shape)
        k, b, mass, h, drag = float(sim._arrays.c[0]), 0.3, 1e-3, 0.01, 0.01
        topo = (m.slot_neighbour, m.slot_rest.astype(np.float64),
                m.slot_rest_table.astype(np.float64), m.slot_stiffness_table.astype(np.float64),
                not m.uniform)  # fmt: skip
        system = (x64, V, F, topo, free, k, b, mass, h, drag, m)
        for name in KERNELS:
            outs = [_solve(mod, name, system) for mod in (old, new)]
            same = outs[0][0] == outs[1][0] and all(
                np.array_equal(a, c) for a, c in zip(outs[0][1], outs[1][1], strict=True)
            )
            ok &= same
            print(f"{scene:12s} {name:20s} iterations {outs[0][0]}/{outs[1][0]} identical={same}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
