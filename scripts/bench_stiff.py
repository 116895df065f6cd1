"""Stiff block benchmark: wall ms per 10 ms frame against the particle count, per integrator.

The ``stiff_block`` scene's settings (k = 1e5 N/m, 1 g particles, no spring damping, dt = 10 ms,
gravity, floor with mu = 0.8, float64, a 0.4 m block dropped from 0.5 m) on blocks of n^3
particles, n in 8..24, for

- ``semi-implicit-euler`` with ``substeps = "auto"`` (explicit, 232 substeps here),
- ``implicit-euler`` (backward Euler by PCG, 1 step per frame),
- ``vbd`` (backward Euler by Vertex Block Descent, 1 step per frame),
- Newton's ``SolverVBD`` on the CPU (an optional comparison, when ``--newton-python`` names an
  interpreter with ``newton`` and ``warp-lang``; run in that interpreter as a subprocess).

Each configuration runs the drop's first ``--warm`` frames untimed (compilation, the fall, the
impact: its slowest frame is reported as ``impact_ms``), then times ``--frames`` frames of the
block resting on the floor, and reports the median (and 90th percentile) frame, the fitted
exponent of ms ~ particles^e, and (``--factor``) the cost of one direct solve with the
projective-dynamics global matrix (Liu et al. 2013) for comparison. ``height`` is the block's
final height [m] (0.4 at rest: a check that the run stayed sane).

    python scripts/bench_stiff.py --out docs/physics                  # the figures
    python scripts/bench_stiff.py --quick                             # smoke test
    python scripts/bench_stiff.py --newton-python /tmp/nvenv/bin/python
    python scripts/bench_stiff.py --compare OLD_CHECKOUT --integrators vbd --sizes 12 16 20
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

K, MASS, DT, SIZE, OFFSET, MU = 1.0e5, 1.0e-3, 0.01, 0.4, 0.5, 0.8
RK4_SUBSTEPS = 400  # the rk4 reference's steps per 10 ms frame (25 us: 1/9 of its stable step)


def make_sim(n: int, integrator: str, *, k: float = K):
    from softbody_server.physics import Simulator
    from softbody_server.scene import BodySpec, Effects, Floor, Material, Scene

    scene = Scene(
        name="stiff_block",
        bodies=[BodySpec(block=(n, n, n), size=SIZE, neighbours=26, offset=(0.0, OFFSET, 0.0))],
        material=Material(stiffness=k, damping=0.0, particle_mass=MASS),
        effects=Effects(
            gravity=(0.0, -9.81, 0.0),
            spring_damping=False,
            floor=Floor(height=0.0, friction=MU, restitution=0.0),
        ),
        integrator=integrator,
        dt=DT,
        substeps="auto" if integrator == "semi-implicit-euler" else 1,
        precision="float64",
    )
    return Simulator(scene)


def time_ours(n: int, integrator: str, frames: int, warm: int, budget_s: float,
              k: float = K) -> dict:  # fmt: skip
    """The drop's first ``warm`` frames (fall and impact; their slowest is ``impact_ms``), then
    up to ``frames`` timed frames of the block resting on the floor (within ``budget_s``)."""
    sim = make_sim(n, integrator, k=k)
    impact = 0.0
    for f in range(warm):
        st = sim.step()
        if f > 0:  # frame 0 may compile
            impact = max(impact, st.wall_ms)
    times, iters = [], []
    t_start = time.perf_counter()
    for _ in range(frames):
        st = sim.step()
        if st.events:
            raise RuntimeError(f"{integrator} {n}^3: {st.events[0]}")
        times.append(st.wall_ms)
        iters.append(st.cg_iterations)
        if time.perf_counter() - t_start > budget_s and len(times) >= 5:
            break
    x = np.asarray(sim.positions, np.float64)
    return {
        "integrator": integrator,
        "n": n,
        "particles": n**3,
        "substeps": sim.substep_count(),
        "frames": len(times),
        "ms_median": float(np.median(times)),
        "ms_p90": float(np.percentile(times, 90)),
        "impact_ms": impact,
        "iterations_median": float(np.median(iters)),
        "height": float(np.ptp(x[:, 1])),
    }


def newton_worker(n: int, frames: int, warm: int, iterations: int) -> dict:
    """Runs inside the Newton interpreter: the same block with Newton's SolverVBD on the CPU."""
    import newton
    import warp as wp

    wp.config.quiet = True
    wp.set_device("cpu")
    b = newton.ModelBuilder()
    g = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)
    pos = g * (SIZE / (n - 1)) + np.array([0.0, OFFSET, 0.0])
    for p in pos:
        b.add_particle(wp.vec3(*p), wp.vec3(0.0, 0.0, 0.0), MASS, radius=0.25 * SIZE / (n - 1))
    index = {tuple(c): i for i, c in enumerate(g.tolist())}
    dirs = [(a, c, d) for a in (-1, 0, 1) for c in (-1, 0, 1) for d in (-1, 0, 1)]
    dirs = [d for d in dirs if d > (0, 0, 0)]
    for i, c in enumerate(g.tolist()):
        for d in dirs:
            j = index.get((c[0] + d[0], c[1] + d[1], c[2] + d[2]))
            if j is not None:
                b.add_spring(i, j, K, 0.0, 0.0)
    b.add_ground_plane()
    b.color()
    model = b.finalize(device="cpu")
    model.soft_contact_mu = MU
    solver = newton.solvers.SolverVBD(model, iterations=iterations)
    s0, s1 = model.state(), model.state()
    control = model.control()
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()
    times = []
    impact = 0.0
    for f in range(warm + frames):
        t0 = time.perf_counter()
        s0.clear_forces()
        pipeline.collide(s0, contacts)
        solver.step(s0, s1, control, contacts, DT)
        s0, s1 = s1, s0
        wp.synchronize()
        ms = 1e3 * (time.perf_counter() - t0)
        if f >= warm:
            times.append(ms)
        elif f > 0:
            impact = max(impact, ms)
    x = s0.particle_q.numpy()
    return {
        "integrator": f"newton-vbd-{iterations}",
        "n": n,
        "particles": n**3,
        "substeps": 1,
        "frames": len(times),
        "ms_median": float(np.median(times)),
        "ms_p90": float(np.percentile(times, 90)),
        "impact_ms": impact,
        "iterations_median": float(iterations),
        "height": float(np.ptp(x[:, 1])),
    }


def time_pd_solve(n: int) -> dict:
    """One direct solve (3 right-hand sides) with the projective-dynamics global matrix
    M + h^2 L, factored once by SuperLU (minimum degree on A + A^T): a lower bound for one
    local/global iteration."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as sla

    from softbody_server.geometry.lattice import block_lattice

    lat = block_lattice(n, spacing=SIZE / (n - 1), neighbours=26)
    s = lat.springs
    P = n**3
    w = np.full(len(s), DT * DT * K)
    i, j = s[:, 0], s[:, 1]
    L = sp.coo_matrix((np.r_[-w, -w], (np.r_[i, j], np.r_[j, i])), shape=(P, P)).tocsr()
    A = (L + sp.diags(-np.asarray(L.sum(axis=1)).ravel() + MASS)).tocsc()
    t0 = time.perf_counter()
    lu = sla.splu(A, permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})
    factor_ms = 1e3 * (time.perf_counter() - t0)
    rhs = np.random.default_rng(0).random((P, 3))
    ts = []
    for _ in range(5):
        t0 = time.perf_counter()
        lu.solve(rhs)
        ts.append(1e3 * (time.perf_counter() - t0))
    return {
        "integrator": "pd-global-solve",
        "n": n,
        "particles": P,
        "substeps": 1,
        "frames": 5,
        "ms_median": float(np.median(ts)),
        "ms_p90": float(np.max(ts)),
        "iterations_median": 1.0,
        "height": float("nan"),
        "factor_ms": factor_ms,
    }


def accuracy_run(n: int, integrator: str, *, iterations: int = 0, tol: float = 1e-3,
                 seconds=(0.2, 0.5, 1.0)) -> tuple[dict, float]:  # fmt: skip
    """Positions at ``seconds`` of the accuracy scene: the block released flat 0.05 m above the
    floor sliding at 1 m/s (it lands at 0.1 s and friction stops it at about 0.23 s), then from
    0.4 to 0.7 s a 0.2 N push on each particle of its top layer's back edge (it deforms and
    recovers). No bifurcation (a tipping block would be chaotic). Returns
    ({t: (P, 3) positions}, wall ms per frame). ``integrator = "rk4"``: the study's reference,
    RK4 in ``RK4_SUBSTEPS`` compiled steps per frame (``study.reference.rk4_frame``)."""
    from softbody_server.study.reference import rk4_frame

    sim = make_sim(n, integrator)
    if integrator == "implicit-euler":
        sim.set_params(implicit_tolerance=tol, implicit_max_iterations=100000)
    x0 = np.asarray(sim.positions, np.float64).copy()
    x0[:, 1] -= OFFSET - 0.05
    v = np.zeros_like(x0)
    v[:, 0] = 1.0
    sim.set_state(positions=x0, velocities=v)
    edge = np.nonzero((x0[:, 1] > x0[:, 1].max() - 1e-9) & (x0[:, 0] < x0[:, 0].min() + 1e-9))[0]
    if integrator == "vbd":
        from softbody_server.physics.solvers.vbd import VBDSolver

        sim.solver.vbd = VBDSolver(sim.model, iterations=iterations)
    out = {}
    t0 = time.perf_counter()
    frames = 0
    for t in seconds:
        while sim.time < t - 1e-9:
            if abs(sim.time - 0.4) < 1e-9:
                sim.set_local_force(edge, (0.2, 0.0, 0.0))
            if abs(sim.time - 0.7) < 1e-9:
                sim.clear_local_force()
            if integrator == "rk4":
                rk4_frame(sim, RK4_SUBSTEPS)
            else:
                st = sim.step()
                if st.events:
                    raise RuntimeError(f"{integrator}: {st.events[0]}")
            frames += 1
        out[t] = np.asarray(sim.positions, np.float64).copy()
    return out, 1e3 * (time.perf_counter() - t0) / frames


def accuracy(n: int, iteration_list, out_dir: Path | None) -> list[dict]:
    """Position error of ``vbd`` against converged backward Euler (``implicit-euler`` at PCG
    tolerance 1e-10), against ``vbd`` itself at 1000 iterations and against the study's
    reference (``rk4`` at 25 us: the true motion, so this error includes backward Euler's own
    numerical damping at 10 ms), per iteration count."""
    ref, ref_ms = accuracy_run(n, "implicit-euler", tol=1e-10)
    own, _ = accuracy_run(n, "vbd", iterations=1000)
    true, _ = accuracy_run(n, "rk4")
    rows = []
    for it in iteration_list:
        x, ms = accuracy_run(n, "vbd", iterations=it)
        r = {"n": n, "iterations": it, "ms_per_frame": ms}
        for t in x:
            r[f"err_be_{t:g}s"] = float(np.sqrt(((x[t] - ref[t]) ** 2).sum(1).mean())) / SIZE
            r[f"err_vbd1000_{t:g}s"] = float(np.sqrt(((x[t] - own[t]) ** 2).sum(1).mean())) / SIZE
            r[f"err_rk4_{t:g}s"] = float(np.sqrt(((x[t] - true[t]) ** 2).sum(1).mean())) / SIZE
        rows.append(r)
        print(f"vbd {n}^3, {it:>4} iterations: {ms:7.2f} ms/frame; error / size vs BE "
              f"{r['err_be_0.2s']:.2e} (0.2 s) {r['err_be_0.5s']:.2e} (0.5 s) {r['err_be_1s']:.2e} "
              f"(1 s); vs vbd-1000 {r['err_vbd1000_0.2s']:.2e} {r['err_vbd1000_0.5s']:.2e} "
              f"{r['err_vbd1000_1s']:.2e}; vs rk4 {r['err_rk4_0.2s']:.2e} {r['err_rk4_0.5s']:.2e} "
              f"{r['err_rk4_1s']:.2e}", flush=True)  # fmt: skip
    d = float(np.sqrt(((own[1.0] - ref[1.0]) ** 2).sum(1).mean())) / SIZE
    print(f"vbd-1000 vs BE (tol 1e-10, {ref_ms:.0f} ms/frame) at 1 s: {d:.2e} of the size")
    for t in (0.2, 1.0):
        e = float(np.sqrt(((ref[t] - true[t]) ** 2).sum(1).mean())) / SIZE
        print(f"BE (tol 1e-10) vs rk4 at {t:g} s: {e:.2e} of the size (backward Euler's own error)")
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        keys = list(rows[0])
        with open(out_dir / "stiff_accuracy.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(rows)
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        its = [r["iterations"] for r in rows]
        for key, style in (("err_be_0.2s", "o-"), ("err_be_0.5s", "^-"), ("err_be_1s", "s-"),
                           ("err_vbd1000_0.2s", "o:"), ("err_vbd1000_0.5s", "^:"),
                           ("err_vbd1000_1s", "s:"), ("err_rk4_0.2s", "o--"),
                           ("err_rk4_1s", "s--")):  # fmt: skip
            ax.loglog(its, [max(r[key], 1e-12) for r in rows], style, label=key)
        ax.set_xlabel("vbd iterations per step")
        ax.set_ylabel("RMS position error / block size")
        ax.set_title(f"vbd accuracy, {n}^3 stiff block (k = 1e5 N/m, 1 g, 10 ms)")
        ax.legend(fontsize=7)
        ax.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        fig.savefig(out_dir / "stiff_accuracy.png", dpi=120)
    return rows


_COMPARE_CHILD = r"""
import json, sys, time
import numpy as np
sys.path.insert(0, sys.argv[1])
from bench_stiff import make_sim
out = {}
for n in map(int, sys.argv[3:]):
    sim = make_sim(n, sys.argv[2])
    for _ in range(60):
        sim.step()
    ts = []
    for _ in range(60):
        t0 = time.perf_counter()
        sim.step()
        ts.append(1e3 * (time.perf_counter() - t0))
    out[n] = (float(np.median(ts)), float(min(ts)))
print(json.dumps(out))
"""


def compare(old: Path, sizes, integrator: str, rounds: int) -> None:
    """Old against new code, alternately in separate processes (each with its checkout first on
    PYTHONPATH, this script's ``make_sim``): median and minimum ms per frame, block resting."""
    import os
    import statistics

    here = Path(__file__).resolve().parent
    res = {"old": [], "new": []}
    for _ in range(rounds):
        for tag, tree in (("old", old.resolve()), ("new", here.parent)):
            cmd = [sys.executable, "-c", _COMPARE_CHILD, str(here), integrator,
                   *map(str, sizes)]  # fmt: skip
            env = dict(os.environ, PYTHONPATH=str(tree))
            out = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, check=True)
            res[tag].append(json.loads(out.stdout.strip().splitlines()[-1]))
    for n in map(str, sizes):
        mo, mn = (statistics.median(x[n][0] for x in res[t]) for t in ("old", "new"))
        lo, ln = (min(x[n][1] for x in res[t]) for t in ("old", "new"))
        print(f"{integrator} {n}^3: median old {mo:.2f} new {mn:.2f} ms ({mo / mn:.2f}x) | "
              f"min old {lo:.2f} new {ln:.2f} ms ({lo / ln:.2f}x)", flush=True)  # fmt: skip


def time_cuts(n: int, integrator: str, cuts: int = 5) -> None:
    """A cut (5 particles of the top layer) on the resting block: ms for ``Simulator.cut``
    (the model's tables and, at the next step, the solver's update) and for the frame after
    it, against a plain frame; then a live k change."""
    sim = make_sim(n, integrator)
    for _ in range(60):
        sim.step()
    plain = []
    for _ in range(10):
        plain.append(sim.step().wall_ms)
    x = np.asarray(sim.positions)
    top = np.nonzero(x[:, 1] > x[:, 1].max() - 1e-6)[0]
    for i in range(cuts):
        t0 = time.perf_counter()
        sim.cut(top[5 * i : 5 * i + 5])
        t1 = time.perf_counter()
        sim.step()
        t2 = time.perf_counter()
        print(f"{integrator} {n}^3 cut: {1e3 * (t1 - t0):.1f} ms, next frame {1e3 * (t2 - t1):.1f} "
              f"ms (plain frame {np.median(plain):.1f} ms)", flush=True)  # fmt: skip
    t0 = time.perf_counter()
    sim.set_params(stiffness=2.0 * K)
    t1 = time.perf_counter()
    sim.step()
    t2 = time.perf_counter()
    print(f"{integrator} {n}^3 k change: {1e3 * (t1 - t0):.1f} ms, next frame "
          f"{1e3 * (t2 - t1):.1f} ms", flush=True)  # fmt: skip


def exponent(rows: list[dict]) -> float:
    if len(rows) < 2:
        return float("nan")
    p = np.log([r["particles"] for r in rows])
    t = np.log([r["ms_median"] for r in rows])
    return float(np.polyfit(p, t, 1)[0])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[8, 12, 16, 20, 24])
    ap.add_argument(
        "--integrators", nargs="+", default=["vbd", "semi-implicit-euler", "implicit-euler"]
    )
    ap.add_argument("--frames", type=int, default=40, help="timed frames, resting on the floor")
    ap.add_argument("--stiffness", type=float, default=K, help="k [N/m] (default 1e5)")
    ap.add_argument("--warm", type=int, default=45, help="untimed frames first (drop, impact)")
    ap.add_argument("--budget", type=float, default=30.0, help="[s] at most per configuration")
    ap.add_argument("--newton-python", default=None, help="interpreter with newton + warp-lang")
    ap.add_argument("--newton-iterations", type=int, default=10)
    ap.add_argument("--factor", action="store_true", help="also time a PD global solve")
    ap.add_argument("--out", type=Path, default=None, help="folder for stiff.csv / stiff.png")
    ap.add_argument("--quick", action="store_true", help="smoke test: 2 sizes, few frames")
    ap.add_argument("--accuracy", type=int, default=None, metavar="N",
                    help="instead: vbd error against converged BE, N^3 block")  # fmt: skip
    ap.add_argument(
        "--iterations", type=int, nargs="+", default=[1, 2, 3, 5, 7, 10, 15, 20, 30, 50]
    )
    ap.add_argument("--compare", type=Path, default=None, metavar="OLD",
                    help="instead: old (a checkout) against this code, alternately")  # fmt: skip
    ap.add_argument("--rounds", type=int, default=3, help="rounds of --compare")
    ap.add_argument("--cuts", action="store_true", help="instead: time cuts and a k change")
    ap.add_argument("--newton-worker", type=int, default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.cuts:
        for n in a.sizes:
            for integ in a.integrators:
                time_cuts(n, integ)
        return 0
    if a.compare is not None:
        for integ in a.integrators:
            compare(a.compare, a.sizes, integ, a.rounds)
        return 0
    if a.newton_worker is not None:
        print(json.dumps(newton_worker(a.newton_worker, a.frames, a.warm, a.newton_iterations)))
        return 0
    if a.accuracy is not None:
        accuracy(a.accuracy, a.iterations, a.out)
        return 0
    if a.quick:
        a.sizes, a.frames, a.warm, a.budget = [6, 8], 5, 40, 5.0
    rows = []
    for n in a.sizes:
        for integ in a.integrators:
            r = time_ours(n, integ, a.frames, a.warm, a.budget, a.stiffness)
            rows.append(r)
            print(f"{integ:>20} {n:>2}^3 {r['particles']:>6} particles: {r['ms_median']:8.2f} ms "
                  f"median, impact {r['impact_ms']:.1f} ms ({r['frames']} frames, "
                  f"{r['substeps']} substeps, {r['iterations_median']:.0f} iterations)",
                  flush=True)  # fmt: skip
        if a.newton_python:
            cmd = [a.newton_python, __file__, "--newton-worker", str(n), "--frames",
                   str(a.frames), "--warm", str(a.warm), "--newton-iterations",
                   str(a.newton_iterations)]  # fmt: skip
            out = subprocess.run(cmd, capture_output=True, text=True, check=False)
            if out.returncode == 0:
                r = json.loads(out.stdout.strip().splitlines()[-1])
                rows.append(r)
                print(
                    f"{r['integrator']:>20} {n:>2}^3: {r['ms_median']:8.2f} ms median", flush=True
                )
            else:
                print(f"newton failed at {n}^3: {out.stderr.strip().splitlines()[-1:]}")
        if a.factor:
            r = time_pd_solve(n)
            rows.append(r)
            print(f"{'pd-global-solve':>20} {n:>2}^3: {r['ms_median']:8.2f} ms per solve, "
                  f"factor {r['factor_ms']:.0f} ms", flush=True)  # fmt: skip
    names = list(dict.fromkeys(r["integrator"] for r in rows))
    for name in names:
        sel = [r for r in rows if r["integrator"] == name]
        print(f"{name}: ms ~ particles^{exponent(sel):.2f}")
    if a.out is not None:
        a.out.mkdir(parents=True, exist_ok=True)
        keys = ["integrator", "n", "particles", "substeps", "frames", "ms_median", "ms_p90",
                "impact_ms", "iterations_median", "height", "factor_ms"]  # fmt: skip
        with open(a.out / "stiff.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
            w.writeheader()
            for r in rows:
                w.writerow({k: r.get(k, "") for k in keys})
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        for name in names:
            sel = [r for r in rows if r["integrator"] == name]
            ax.loglog([r["particles"] for r in sel], [r["ms_median"] for r in sel], "o-",
                      label=f"{name} (exponent {exponent(sel):.2f})")  # fmt: skip
        ax.axhline(10.0, color="k", ls="--", lw=0.8, label="10 ms: real time at 100 Hz")
        ax.set_xlabel("particles")
        ax.set_ylabel("wall ms per 10 ms frame (median)")
        ax.set_title("stiff block: k = 1e5 N/m, 1 g, floor mu = 0.8, dt = 10 ms")
        ax.legend(fontsize=7)
        ax.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        fig.savefig(a.out / "stiff.png", dpi=120)
        print(f"wrote {a.out / 'stiff.csv'} and {a.out / 'stiff.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
