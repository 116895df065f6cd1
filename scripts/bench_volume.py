"""Cost of the inversion-recovery volume term: one substep with and without ``[effects.volume]``.

    python scripts/bench_volume.py [--sizes 13 47] [--repeats 200] [--frames 0] [--integrator I]

Full n^3 blocks, 26 neighbours, semi-implicit Euler (or ``--integrator``), damping + gravity +
floor, float32; the two variants are measured alternately in one run (medians of per-substep
wall time). With
``--frames N`` also N whole frames each (``Simulator.step``: the explicit step fuses the volume
term, so a frame is one launch of all its substeps), alternately: the median and the 10th
percentile of the frame times (a shared machine often preempts a millisecond frame: the low
percentile is the undisturbed cost). For old-vs-new comparisons run it in both checkouts
alternately (ratios, not times: the machine's load changes between runs).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from softbody_server.physics.simulator import Simulator
from softbody_server.scene import load_scene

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


def make(n: int, volume: bool, folder: Path, integrator: str = "semi-implicit-euler") -> Simulator:
    path = folder / f"b{n}{int(volume)}.toml"
    vol = "[effects.volume]" if volume else ""
    text = SCENE.format(n=n, size=0.1 * (n - 1), volume=vol, integrator=integrator)
    path.write_text(text)
    sim = Simulator(load_scene(path))
    sim.step(2)  # compile / load
    return sim


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[13, 47])
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--frames", type=int, default=0)
    ap.add_argument("--integrator", default="semi-implicit-euler")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.sizes:
            sims = {v: make(n, v, Path(tmp), args.integrator) for v in (False, True)}
            times = {False: [], True: []}
            for _ in range(args.repeats):
                for v, sim in sims.items():
                    t0 = time.perf_counter()
                    sim.substep()
                    times[v].append(time.perf_counter() - t0)
            off, on = (1e3 * float(np.median(times[v])) for v in (False, True))
            subs = {v: s.substep_count() for v, s in sims.items()}
            print(
                f"{n}^3: substep {off:.3f} ms without, {on:.3f} ms with the volume term "
                f"({on / off:.2f}x); substeps per frame {subs[False]} -> {subs[True]}; "
                f"frame cost ratio {on * subs[True] / (off * subs[False]):.2f}x"
            )
            if args.frames:
                ft = {False: [], True: []}
                for _ in range(args.frames):
                    for v, sim in sims.items():
                        t0 = time.perf_counter()
                        sim.step()
                        ft[v].append(time.perf_counter() - t0)
                for label, q in (("median", 50), ("10th percentile", 10)):
                    f_off, f_on = (1e3 * float(np.percentile(ft[v], q)) for v in (False, True))
                    print(f"{n}^3: frame {label} {f_off:.3f} ms without, {f_on:.3f} ms with "
                          f"({f_on / f_off:.2f}x)")  # fmt: skip


if __name__ == "__main__":
    main()
