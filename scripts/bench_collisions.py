"""Cost of collisions (issue 10): contacts between bodies, and a 100k-face mesh obstacle.

    python scripts/bench_collisions.py [--repeats 40] [--csv out.csv] [--only two,bodies,drop,mesh]
    python scripts/bench_collisions.py --old /path/to/old/checkout --rounds 2 [the same options]
    python scripts/bench_collisions.py --only drop --parts --clock cpu   (where drop's time goes)

1. Two 22^3 blocks (10,648 particles each, spacing 0.05 m), the upper resting on the lower:
   the wall time of one substep (forces + update) and of one frame (dt = 10 ms, "auto"
   substeps) with and without ``[effects.collisions]``.
2. 1, 4 and 16 blocks of 10^3 particles side by side and stacked, in contact: per substep with
   and without ``[effects.collisions]``.
3. ``drop``: 16 blocks of 10^3 dropped in four columns onto each other and the floor (falls,
   impacts, settling: the pair list is rebuilt as the particles move), 150 frames: the mean
   substep time with and without ``[effects.collisions]``, both sims taking the substeps the
   colliding one needs, alternated frame by frame.
4. A static mesh obstacle of at least 100k faces (a 224 x 224 UV sphere: 198,912 faces): the
   signed distance grid's build time at load, and the per-substep cost of the projection with
   a 10^3 block on it.

``--old``: this script runs on the old checkout's package and on this one, alternately (old
first in each of ``--rounds`` rounds), each in its own process; it prints each case's ratio
(with / without collisions) for both, medians over the rounds, and old / new of the time with.

semi-implicit Euler, float32, damping + gravity + floor, ``--threads`` fixed. The variants of
each case are measured alternately in one run; medians of per-call times (``--clock``), the
``drop`` case a mean over its run. The contact term's pair list (a skin, rebuilt only when a
particle moved half of it) makes resting contact cheaper than moving contact: ``bodies`` and
``two`` measure bodies at rest in contact, ``drop`` moving ones.
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from softbody_server.physics.simulator import Simulator
from softbody_server.scene import load_scene

HEAD = """
[simulation]
integrator = "semi-implicit-euler"
[material]
stiffness = 500.0
damping = 0.5
particle_mass = 0.01
[effects]
gravity = [0.0, -9.81, 0.0]
[effects.floor]
height = 0.0
"""


def block(n, spacing, offset):
    return (f"[[bodies]]\nblock = [{n}, {n}, {n}]\nsize = {spacing * (n - 1)}\n"
            f"offset = [{offset[0]}, {offset[1]}, {offset[2]}]\n")  # fmt: skip


def make(folder: Path, name: str, text: str) -> Simulator:
    path = folder / f"{name}.toml"
    path.write_text(text)
    sim = Simulator(load_scene(path))
    sim.step(2)  # compile / load
    return sim


def substep(sim) -> None:
    """One raw substep of the frame's current substep length (computed once per sim: the
    simulator computes it once per frame, so it is not part of a substep's cost)."""
    h = sim.__dict__.get("_bench_h")
    if h is None:
        h = sim.__dict__["_bench_h"] = sim.params.dt / sim.substep_count()
    sim.substep(h)


CLOCK = time.perf_counter  # --clock cpu: time.thread_time (one thread: the work is this thread's)


def alternate(sims: dict, fn, repeats: int) -> dict:
    times = {k: [] for k in sims}
    for _ in range(repeats):
        for k, sim in sims.items():
            t0 = CLOCK()
            fn(sim)
            times[k].append(CLOCK() - t0)
    return {k: float(np.median(v)) for k, v in times.items()}


def stack_bodies(count: int, n: int, a: float) -> str:
    """``count`` n^3 blocks: columns of up to 4, side by side, each resting on the one below."""
    size = a * (n - 1)
    gap = 0.8 * a  # the contact distance: resting in contact
    cols = max(1, count // 4)
    out = []
    for i in range(count):
        col, level = divmod(i, 4) if count >= 4 else (0, i)
        x = (col % max(1, int(np.sqrt(cols)))) * (size + gap)
        z = (col // max(1, int(np.sqrt(cols)))) * (size + gap)
        out.append(block(n, a, (x, level * (size + gap), z)))
    return "".join(out)


def drop_bodies(count: int, n: int, a: float) -> str:
    """``count`` n^3 blocks in columns of 4 (two by two), 1.5 block sizes apart vertically,
    every other level shifted 0.3 a (they land on the pockets' flanks)."""
    size = a * (n - 1)
    out = []
    for i in range(count):
        col, level = divmod(i, 4)
        x = (col % 2) * (size + 0.8 * a) + 0.3 * a * (level % 2)
        z = (col // 2) * (size + 0.8 * a)
        out.append(block(n, a, (x, 0.2 + 1.5 * size * level, z)))
    return "".join(out)


def drop_parts(sim) -> None:
    """``--parts``: where the contact term's time goes in the ``drop`` run (a second run, its
    kernels timed one by one with ``CLOCK``; the timing adds a little to each)."""
    import softbody_server.physics.collide.term as term_module

    term = sim._arrays.terms[0]
    term.fused = False  # (the skin check as its own call, to time it)
    spent = {}

    def timed(name, fn):
        def call(*a, **k):
            t0 = CLOCK()
            out = fn(*a, **k)
            spent[name] = spent.get(name, 0.0) + CLOCK() - t0
            return out

        return call

    names = {"moved_beyond": "skin check", "build_grid": "rebuild: grid",
             "list_pairs": "rebuild: pairs", "allowance": "rebuild: allowance"}  # fmt: skip
    saved = {n: getattr(term_module, n) for n in names if hasattr(term_module, n)}
    run = term._run
    for n, fn in saved.items():  # (an older checkout may lack some)
        setattr(term_module, n, timed(names[n], fn))
    term._run = lambda kernel, *a: timed(
        {"fill_rows": "rebuild: rows"}.get(kernel.__name__, "forces"), run
    )(kernel, *a)
    count = 0
    try:
        for _ in range(150):
            n = sim.substep_count()
            h = sim.params.dt / n
            for _ in range(n):
                sim.substep(h)
            count += n
    finally:
        for n, fn in saved.items():
            setattr(term_module, n, fn)
        del term._run
    print(f"  drop parts (ms per substep, {term.builds} builds): " + ", ".join(
        f"{k} {v / count * 1e3:.4f}" for k, v in spent.items()))  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=40)
    ap.add_argument("--csv", type=Path, default=None)
    ap.add_argument("--threads", type=int, default=1,
                    help="numba threads, fixed (default 1: on a shared machine a two-thread step "
                    "waits for a descheduled thread, and the tuner's choice would differ between "
                    "the variants)")  # fmt: skip
    ap.add_argument("--only", default="two,bodies,drop,mesh",
                    help="cases to run, comma separated (two, bodies, drop, mesh)")  # fmt: skip
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                    help="wall: perf_counter; cpu: this thread's CPU time (on a loaded machine "
                    "it leaves out the time waited descheduled; needs --threads 1)")  # fmt: skip
    ap.add_argument("--old", type=Path, default=None,
                    help="a checkout of the old code: run old and new alternately")  # fmt: skip
    ap.add_argument("--rounds", type=int, default=2, help="rounds of old and new (--old)")
    ap.add_argument("--parts", action="store_true",
                    help="drop: also time the contact term's kernels one by one")  # fmt: skip
    args = ap.parse_args()
    if args.old is not None:
        compare(args)
        return
    only = set(args.only.split(","))
    global CLOCK
    if args.clock == "cpu":
        CLOCK = time.thread_time
    import numba

    from softbody_server.physics.kernels import threads

    threads.ADAPTIVE_THREADS = False
    numba.set_num_threads(args.threads)
    print(f"numba threads: {args.threads}, clock: {args.clock}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        # 1. two 10k bodies in contact
        if "two" in only:
            a, n = 0.05, 22
            bodies = stack_bodies(2, n, a)
            col = "[effects.collisions]\n"
            sims = {c: make(folder, f"two{c}", HEAD + bodies + (col if c else ""))
                    for c in (False, True)}  # fmt: skip
            sub = alternate(sims, substep, args.repeats)
            frame = alternate(sims, lambda s: s.step(1), args.repeats)
            P = sims[True].model.particle_count
            subs = {c: s.substep_count() for c, s in sims.items()}
            pairs = sims[True]._arrays.terms[0].pairs(sims[True].state.x)[0]
            print(f"two {n}^3 bodies ({P} particles, {pairs} contact pairs):")
            print(f"  substep  without {sub[False] * 1e3:.2f} ms  with {sub[True] * 1e3:.2f} ms  "
                  f"ratio {sub[True] / sub[False]:.2f}")  # fmt: skip
            print(f"  frame    without {frame[False] * 1e3:.1f} ms ({subs[False]} substeps)  with "
                  f"{frame[True] * 1e3:.1f} ms ({subs[True]} substeps)  ratio "
                  f"{frame[True] / frame[False]:.2f}")  # fmt: skip
            rows.append(["two_bodies", P, sub[False], sub[True], frame[False], frame[True]])
        # 2. 1, 4, 16 bodies of 10^3
        if "bodies" in only:
            for count in (1, 4, 16):
                bodies = stack_bodies(count, 10, 0.1)
                sims = {c: make(folder, f"m{count}{c}",
                                HEAD + bodies + ("[effects.collisions]\n" if c else ""))
                        for c in (False, True)}  # fmt: skip
                sub = alternate(sims, substep, args.repeats)
                P = sims[True].model.particle_count
                print(f"{count:2d} bodies ({P:5d} particles): substep without "
                      f"{sub[False] * 1e3:.3f} ms  with {sub[True] * 1e3:.3f} ms  ratio "
                      f"{sub[True] / sub[False]:.2f}")  # fmt: skip
                rows.append([f"bodies_{count}", P, sub[False], sub[True], "", ""])
        # 3. 16 bodies dropped onto each other
        if "drop" in only:
            col = "[effects.collisions]\n"
            bodies = drop_bodies(16, 10, 0.1)
            sims = {c: make(folder, f"drop{c}", HEAD + bodies + (col if c else ""))
                    for c in (False, True)}  # fmt: skip
            total = {False: 0.0, True: 0.0}
            count = 0
            for _ in range(150):
                n = sims[True].substep_count()
                h = sims[True].params.dt / n
                for c, sim in sims.items():
                    t0 = CLOCK()
                    for _ in range(n):
                        sim.substep(h)
                    total[c] += CLOCK() - t0
                count += n
            term = sims[True]._arrays.terms[0]
            builds = getattr(term, "builds", None)  # the pair list's rebuilds (None: no list)
            print(f"drop 16 bodies ({sims[True].model.particle_count} particles, {count} "
                  f"substeps, pair list builds {builds}): substep without "
                  f"{total[False] / count * 1e3:.3f} ms  with {total[True] / count * 1e3:.3f} ms"
                  f"  ratio {total[True] / total[False]:.2f}")  # fmt: skip
            rows.append(["drop_16", sims[True].model.particle_count, total[False] / count,
                         total[True] / count, builds, ""])  # fmt: skip
            if args.parts:
                drop_parts(make(folder, "dropparts", HEAD + bodies + col))
        # 4. a 100k-face mesh obstacle
        if "mesh" in only:
            import trimesh

            mesh = trimesh.creation.uv_sphere(radius=1.0, count=[224, 224])
            path = folder / "sphere100k.obj"
            mesh.export(path)
            faces = len(mesh.faces)
            obstacle = (f'[[obstacles]]\nshape = "mesh"\nmesh = "{path}"\nsize = 0.8\n'
                        "offset = [-0.4, 0.0, -0.4]\n")  # fmt: skip
            body = block(10, 0.05, (-0.22, 0.85, -0.22))
            t0 = time.perf_counter()
            sim_mesh = make(folder, "mesh", HEAD + obstacle + body)
            build = time.perf_counter() - t0
            sim_none = make(folder, "nomesh", HEAD + body)
            sims = {True: sim_mesh, False: sim_none}
            for s in sims.values():
                s.step(20)  # onto the obstacle (or the floor)
            sub = alternate(sims, substep, args.repeats)
            grid = sim_mesh._arrays.obstacles.table[0, 3:6].astype(int)
            print(f"mesh obstacle ({faces} faces, grid {grid[0]}x{grid[1]}x{grid[2]}): load incl. "
                  f"grid {build * 1e3:.0f} ms; substep (1000 particles) without "
                  f"{sub[False] * 1e3:.3f} ms  with {sub[True] * 1e3:.3f} ms  ratio "
                  f"{sub[True] / sub[False]:.2f}")  # fmt: skip
            rows.append(["mesh_100k", 1000, sub[False], sub[True], build, ""])
            # the alternative: exact point-triangle queries (every face; no acceleration structure)
            from softbody_server.physics.obstacles import nearest_triangle_distance

            verts = np.asarray(mesh.vertices, np.float64)
            tri = np.asarray(mesh.faces, np.int64)
            pts = verts[:20] * 1.01
            out = np.empty(len(pts))
            nearest_triangle_distance(verts, tri, pts[:1], out[:1])  # compile
            t0 = time.perf_counter()
            nearest_triangle_distance(verts, tri, pts, out)
            exact = (time.perf_counter() - t0) / len(pts)
            obs = sim_mesh._arrays.obstacles
            many = np.asarray(sim_mesh.positions, np.float64)
            obs.signed_distance(many[:1])  # compile
            t0 = time.perf_counter()
            for _ in range(20):
                obs.signed_distance(many)
            lookup = (time.perf_counter() - t0) / (20 * len(many))
            print(f"  per particle: grid lookup {lookup * 1e9:.0f} ns, exact query over all faces "
                  f"{exact * 1e6:.0f} us ({exact / lookup:.0f}x)")  # fmt: skip
    if args.csv:
        with args.csv.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["case", "particles", "without_s", "with_s", "frame_without_s_or_build",
                        "frame_with_s"])  # fmt: skip
            w.writerows(rows)


def compare(args) -> None:
    """Old and new alternately, each a run of this script in its own process (``--old``)."""
    here = Path(__file__).resolve()
    trees = {"old": args.old.resolve(), "new": here.parent.parent}
    base = [sys.executable, str(here), "--repeats", str(args.repeats), "--threads",
            str(args.threads), "--only", args.only, "--clock", args.clock]  # fmt: skip
    res = {k: [] for k in trees}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for k, tree in trees.items():
                out = Path(tmp) / f"{k}{r}.csv"
                load = os.getloadavg()[0]
                env = dict(os.environ, PYTHONPATH=str(tree))
                run = subprocess.run([*base, "--csv", str(out)], env=env, cwd=tree,
                                     capture_output=True, text=True)  # fmt: skip
                if run.returncode:
                    raise SystemExit(f"the {k} run failed:\n{run.stderr[-3000:]}")
                print(f"round {r + 1} {k} (load {load:.1f}):")
                print("  " + run.stdout.strip().replace("\n", "\n  "))
                with out.open() as f:
                    res[k].append({row[0]: row for row in csv.reader(f)})
    print("case: with/without old -> new (medians over rounds); old/new of the time with")
    for case in res["new"][0]:
        if case == "case":
            continue
        ratio = {k: statistics.median(float(v[case][3]) / float(v[case][2]) for v in res[k])
                 for k in trees}  # fmt: skip
        w = {k: statistics.median(float(v[case][3]) for v in res[k]) for k in trees}
        print(f"  {case:12s} {ratio['old']:.2f} -> {ratio['new']:.2f}   old/new "
              f"{w['old'] / w['new']:.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
