"""Cost of the inversion-recovery volume term: one substep with and without ``[effects.volume]``.

    python scripts/bench_volume.py [--sizes 13 47] [--repeats 200] [--frames 0] [--integrator I]
                                   [--clock wall|cpu] [--old CHECKOUT --rounds 3] [--passes]

Full n^3 blocks, 26 neighbours, semi-implicit Euler (or ``--integrator``), damping + gravity +
floor, float32; the two variants are measured alternately in one run (medians of per-substep
times). With ``--frames N`` also N whole frames each (``Simulator.step``: the explicit step fuses
the volume term, so a frame is one launch of all its substeps), alternately: the median and the
10th percentile of the frame times (a shared machine often preempts a millisecond frame: the
low percentile is the undisturbed cost). ``--clock cpu`` times with the process's CPU time
(``time.process_time``: immune to preemption on a loaded machine, and with several threads the
sum of their work), ``wall`` with ``time.perf_counter``.

``--old CHECKOUT`` compares code versions: every round runs this script once on the old
checkout's package and once on this one's (separate processes, alternately, so both see the same
load) and prints, per size, each version's with/without ratios (median over the rounds) and the
old/new ratio of the with-term times.

``--passes`` profiles the term's two passes on their own (the standalone kernel that ``rk4`` and
``implicit-euler`` call, and each pass alone): median times per particle and the bytes each
moves through memory per particle (each array it streams, counted once; a written array
counts twice, for the write-allocate read), against the fused spring step's (its state and
topology arrays), so one sees whether a pass runs at memory speed or at arithmetic speed.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SCENE = """
[simulation]
integrator = "{integrator}"
[material]
stiffness = 500.0
damping = 0.5
particle_mass = 0.01
[[bodies]]
block = [{n}, {n}, {n}]
size = {size}
offset = [0.0, 0.5, 0.0]
[effects]
gravity = [0.0, -9.81, 0.0]
[effects.floor]
height = 0.0
{volume}
"""
HERE = Path(__file__).resolve().parent.parent


def make(n: int, volume: bool, folder: Path, integrator: str = "semi-implicit-euler"):
    from softbody_server.physics.simulator import Simulator
    from softbody_server.scene import load_scene

    path = folder / f"b{n}{int(volume)}.toml"
    vol = "[effects.volume]" if volume else ""
    text = SCENE.format(n=n, size=0.1 * (n - 1), volume=vol, integrator=integrator)
    path.write_text(text)
    sim = Simulator(load_scene(path))
    sim.step(2)  # compile / load
    return sim


def measure(n: int, args) -> dict:
    """Per-substep and per-frame times [ms] without and with the term, alternately."""
    clock = time.process_time if args.clock == "cpu" else time.perf_counter
    with tempfile.TemporaryDirectory() as tmp:
        sims = {v: make(n, v, Path(tmp), args.integrator) for v in (False, True)}
        times = {False: [], True: []}
        for _ in range(args.repeats):
            for v, sim in sims.items():
                t0 = clock()
                sim.substep()
                times[v].append(clock() - t0)
        out = {"n": n, "subs": [sims[v].substep_count() for v in (False, True)]}
        out["substep"] = [1e3 * float(np.median(times[v])) for v in (False, True)]
        if args.frames:
            ft = {False: [], True: []}
            for _ in range(args.frames):
                for v, sim in sims.items():
                    t0 = clock()
                    sim.step()
                    ft[v].append(clock() - t0)
            for label, q in (("frame", 50), ("frame_p10", 10)):
                out[label] = [1e3 * float(np.percentile(ft[v], q)) for v in (False, True)]
    return out


def passes(n: int, args) -> None:
    """``--passes``: the term's passes alone (see the module doc)."""
    from numba import njit

    from softbody_server.physics.kernels.springs import BLOCK
    from softbody_server.physics.solvers.explicit.kernel import NOALIAS
    from softbody_server.physics.volume import _cell_row, _gather_block, volume_forces_kernel

    @njit(fastmath=True, error_model="numpy", **NOALIAS)
    def cells(X, rows, offs, CF, CR, S, G):
        for r in range(rows.shape[0]):
            _cell_row(X, rows, offs, CF, CR, G, r, S[7, 0])

    @njit(fastmath=True, error_model="numpy", **NOALIAS)
    def gather(G, gptr, gseg, fext, F, S):
        for b in range(gptr.shape[0] - 1):
            _gather_block(gptr, gseg, G, fext, b, b * BLOCK, F, b * BLOCK, True, S[0, 0] * 0)

    clock = time.process_time if args.clock == "cpu" else time.perf_counter
    with tempfile.TemporaryDirectory() as tmp:
        sims = {v: make(n, v, Path(tmp), args.integrator) for v in (False, True)}
    term, P = sims[True]._arrays.volume, sims[True].model.particle_count
    X = sims[True].state.x
    rows, offs, CF, CR, S, G, gptr, gseg = term.step_arrays
    fext, F = np.zeros_like(term.total), np.zeros_like(term.total)
    both = volume_forces_kernel(False)
    runs = {
        "spring substep (no term)": (sims[False].substep, None),
        "cell pass": (lambda: cells(X, rows, offs, CF, CR, S, G), X.nbytes + CF.nbytes
                      + CR.nbytes + 2 * G.nbytes),
        "gather": (lambda: gather(G, gptr, gseg, fext, F, S), G.nbytes + fext.nbytes
                   + 2 * F.nbytes),
        "both (standalone kernel)": (lambda: both(X, *term.step_arrays, fext, F), None),
    }  # fmt: skip
    st = sims[False].state
    m = sims[False].model
    topo = sum(a.nbytes for a in m.topology if hasattr(a, "nbytes"))
    runs["spring substep (no term)"] = (runs["spring substep (no term)"][0],
                                        st.x.nbytes + st.v.nbytes + 2 * (st.x.nbytes
                                        + st.v.nbytes) + topo)  # fmt: skip
    times = {k: [] for k in runs}
    for fn, _ in runs.values():
        fn()
    for _ in range(args.repeats):
        for k, (fn, _) in runs.items():
            t0 = clock()
            fn()
            times[k].append(clock() - t0)
    for k, (_, nbytes) in runs.items():
        t = float(np.median(times[k]))
        line = f"{n}^3 {k}: {1e3 * t:.4f} ms, {1e9 * t / P:.2f} ns per particle"
        if nbytes:
            line += f", {nbytes / P:.0f} B per particle streamed ({nbytes / t / 1e9:.1f} GB/s)"
        print(line)


def report(r: dict) -> None:
    n, (off, on), (s0, s1) = r["n"], r["substep"], r["subs"]
    print(f"{n}^3: substep {off:.4f} ms without, {on:.4f} ms with the volume term "
          f"({on / off:.2f}x); substeps per frame {s0} -> {s1}; "
          f"frame cost ratio {on * s1 / (off * s0):.2f}x")  # fmt: skip
    for key, label in (("frame", "median"), ("frame_p10", "10th percentile")):
        if key in r:
            f0, f1 = r[key]
            print(f"{n}^3: frame {label} {f0:.3f} ms without, {f1:.3f} ms with ({f1 / f0:.2f}x)")


def compare(args, rest: list[str]) -> None:
    """Old against new, alternately in separate processes (see the module doc)."""
    res: dict = {"old": [], "new": []}
    for rnd in range(args.rounds):
        for tag, tree in (("old", args.old.resolve()), ("new", HERE)):
            env = dict(os.environ, PYTHONPATH=str(tree))
            cmd = [sys.executable, str(Path(__file__).resolve()), *rest, "--json"]
            out = subprocess.run(cmd, env=env, cwd=tree, capture_output=True, text=True,
                                 check=True)  # fmt: skip
            rows = [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]
            res[tag].append(rows)
            load = os.getloadavg()[0]
            for r in rows:
                print(f"round {rnd + 1} {tag} (load {load:.1f}): ", end="")
                report(r)
    keys = [k for k in ("substep", "frame", "frame_p10") if k in res["new"][0][0]]
    for i, n in enumerate(args.sizes):
        for k in keys:
            ratio = {t: statistics.median(r[i][k][1] / r[i][k][0] for r in res[t]) for t in res}
            pairs = zip(res["old"], res["new"], strict=True)
            speed = statistics.median(o[i][k][1] / w[i][k][1] for o, w in pairs)
            print(f"{n}^3 {k}: with/without old {ratio['old']:.2f}x, new {ratio['new']:.2f}x; "
                  f"with-term time old/new {speed:.2f}x")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[13, 47])
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--frames", type=int, default=0)
    ap.add_argument("--integrator", default="semi-implicit-euler")
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall")
    ap.add_argument("--old", type=Path, help="a checkout of the old code: compare alternately")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--passes", action="store_true", help="profile the term's passes alone")
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.old is not None:
        rest = [a for a in sys.argv[1:]]
        i = rest.index("--old")
        del rest[i : i + 2]
        compare(args, rest)
        return
    for n in args.sizes:
        if args.passes:
            passes(n, args)
            continue
        r = measure(n, args)
        print(json.dumps(r)) if args.json else report(r)


if __name__ == "__main__":
    main()
