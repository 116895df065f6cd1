"""The contact term's cost, old code against new, in ONE process (issue 10's ``drop`` case).

    NUMBA_NUM_THREADS=1 python scripts/bench_contact_paired.py --old /path/to/old/checkout

``bench_collisions.py --old`` runs old and new in alternate processes: on a shared machine the
load changes between them, and a few percent is lost in the noise. Here three copies of the
``drop`` scene (16 blocks of 10^3 dropped onto each other and the floor, semi-implicit Euler,
float32) step side by side in one process: one with this checkout's contact term, one with the
old checkout's (its ``physics/collide`` package loaded under another name, the rest of the
simulator this checkout's), one without ``[effects.collisions]``; each substep runs on all three
in turn (the order reversed every other substep), timed with this thread's CPU clock. Both
contact terms start from the same state, so when the old and new code compute the same forces
(a bit-identical change) the two runs do the same work substep for substep; the script says
whether their positions ended identical. It prints, per run, each term's step time over the
time without collisions (the issue's ratio) and old / new of the contact term's own time (with
less without), and the medians over ``--runs``. The first frame (compiles) is not counted.
"""

from __future__ import annotations

import argparse
import hashlib
import re
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numba
import numpy as np
from bench_collisions import HEAD, drop_bodies, make  # (scripts/, this script's folder)

from softbody_server.physics.collide import ContactTerm
from softbody_server.physics.collide.slots import P_BODIES, P_M, P_MU, P_SELF
from softbody_server.physics.kernels import threads


def old_package(old: Path):
    """The old checkout's ``physics/collide`` as the package ``old_collide`` (a copy with its
    imports of itself renamed, kept by content so numba's cache persists between runs)."""
    src = old / "softbody_server" / "physics" / "collide"
    files = sorted(src.glob("*.py"))
    if not files:
        raise SystemExit(f"--old: no softbody_server/physics/collide in {old}")
    key = hashlib.sha1(b"".join(f.read_bytes() for f in files)).hexdigest()[:12]
    root = Path(tempfile.gettempdir()) / f"bench-old-collide-{key}"
    pkg = root / "old_collide"
    if not pkg.exists():
        tmp = root / "partial"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        for f in files:
            text = re.sub(r"softbody_server\.physics\.collide\b", "old_collide", f.read_text())
            (tmp / f.name).write_text(text)
        tmp.rename(pkg)
    sys.path.insert(0, str(root))
    import old_collide

    return old_collide


def run(old_collide, frames: int) -> dict:
    """One paired run: total CPU seconds per variant over the counted substeps."""
    col = "[effects.collisions]\n"
    bodies = drop_bodies(16, 10, 0.1)
    with tempfile.TemporaryDirectory() as tmp:
        sims = {k: make(Path(tmp), k, HEAD + bodies + ("" if k == "none" else col))
                for k in ("new", "old", "none")}  # fmt: skip
        made = sims["new"]._arrays.terms[0]
        kw = dict(radius=made.radius, stiffness=made.stiffness, damping=made.damping,
                  friction=made.par[P_MU], mass=made.par[P_M], bodies=made.par[P_BODIES] != 0,
                  self_contacts=made.par[P_SELF] != 0)  # fmt: skip
        terms = {}
        for k, cls in (("new", ContactTerm), ("old", old_collide.ContactTerm)):
            sim = sims[k]
            terms[k] = t = cls(sim.model, **kw)  # fresh: no anchors, a stale list
            t.h = made.h
            sim._arrays.terms = type(sim._arrays.terms)([t])
        total = dict.fromkeys(sims, 0.0)
        count = 0
        keys = list(sims)
        for f in range(frames + 1):
            n = sims["new"].substep_count()
            h = sims["new"].params.dt / n
            for i in range(n):
                for k in keys if i % 2 == 0 else keys[::-1]:
                    t0 = time.thread_time()
                    sims[k].substep(h)
                    if f > 0:
                        total[k] += time.thread_time() - t0
            count += n if f > 0 else 0
        same = np.array_equal(np.asarray(sims["new"].positions), np.asarray(sims["old"].positions))
        builds = {k: t.builds for k, t in terms.items()}
    return dict(total=total, count=count, same=same, builds=builds)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", type=Path, required=True, help="a checkout of the old code")
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--runs", type=int, default=1)
    args = ap.parse_args()
    threads.ADAPTIVE_THREADS = False
    numba.set_num_threads(1)
    old_collide = old_package(args.old.resolve())
    ratios = {"old": [], "new": []}
    costs = []
    for r in range(args.runs):
        res = run(old_collide, args.frames)
        t, c = res["total"], res["count"]
        for k in ratios:
            ratios[k].append(t[k] / t["none"])
        costs.append((t["old"] - t["none"]) / (t["new"] - t["none"]))
        print(f"run {r + 1}: {c} substeps, builds {res['builds']}, positions old == new: "
              f"{res['same']}; ms per substep: " + ", ".join(
                  f"{k} {v / c * 1e3:.4f}" for k, v in t.items())
              + f"; with / without: old {ratios['old'][-1]:.3f}, new {ratios['new'][-1]:.3f}; "
              f"contact term old / new {costs[-1]:.3f}")  # fmt: skip
    med = {k: statistics.median(v) for k, v in ratios.items()}
    print(f"median over {args.runs} run(s): with / without old {med['old']:.3f} -> new "
          f"{med['new']:.3f}; contact term old / new {statistics.median(costs):.3f}")  # fmt: skip


if __name__ == "__main__":
    main()
