"""The spring loop with all nine slot groups in one pass per row segment, against the run loops.

Issue 15's proposed lever (``docs/physics/mesh_speed.md``, sixth stop): instead of one loop per
(block, slot group) run, one loop per *segment* (a stretch of a block where every group's member
offsets are constant), each lane computing all 27 springs and adding the nine group terms to
the force in the same order as the run loops (the force loaded once, stored once). Measured
here on the springs alone (damping on, uniform rest lengths, one thread, no integration):
``ker_runs`` is the package's loop (``kernels.springs._block_springs``), ``ker_nine`` the
segment loop, generated from a template (27 member terms written out). Blocks with a segment
that cannot be widened to whole 16-lane vectors take the package's loop in both.

    python scripts/bench_nine_groups.py [--repeat 300] [--rounds 3]
"""

from __future__ import annotations

import argparse
import time

import numba
import numpy as np
from numba import njit

from softbody_server.physics.benchmark import GRAVITY, block_scene, mesh_scene
from softbody_server.physics.kernels import springs as kn
from softbody_server.physics.kernels import threads
from softbody_server.physics.kernels.springs import BLOCK, _block_springs
from softbody_server.physics.layout import _widen
from softbody_server.physics.simulator import Simulator
from softbody_server.physics.solvers.explicit.kernel import NOALIAS
from softbody_server.scene import Effects, Floor

FT = np.float32
ZERO, ONE, TINY = FT(0), FT(1), FT(1e-30)
OPTS = dict(fastmath=True, nogil=True, error_model="numpy", **NOALIAS)


@njit(**OPTS)
def ker_runs(X, V, run_ptr, runs, groups, bits, slot_rest, rest_tab, kscale_tab, k, b, scratch,
             nine):  # fmt: skip
    """The package's spring loop over every block (``nine`` unused: same signature)."""
    P = X.shape[1]
    for blk in range((P + BLOCK - 1) // BLOCK):
        s = blk * BLOCK
        _block_springs(X, V, run_ptr, runs, groups, bits, slot_rest, rest_tab, kscale_tab, k,
                       b, blk, s, min(BLOCK, P - s), scratch[blk], False, True, FT, ZERO, ONE,
                       TINY)  # fmt: skip


def nine_kernel(G: int):
    """The segment loop for ``G`` groups of three, as source text compiled by numba."""
    L = ["def ker_nine(X, V, run_ptr, runs, groups, bits, slot_rest, rest_tab, kscale_tab, k,",
         "             b, scratch, nine):",
         "    seg_ptr, segs, ok = nine",
         "    P = X.shape[1]",
         "    X1 = X.reshape(3 * P); V1 = V.reshape(3 * P)  # flat: one pointer per stream",
         "    P1 = np.uintp(P); P2 = P1 + P1",
         "    B1 = np.uintp(BLOCK); B2 = np.uintp(2 * BLOCK)"]  # fmt: skip
    for g in range(G):
        for m in range(3):
            L.append(f"    S{g}{m} = groups[{g}, {m}] & 31; "
                     f"L{g}{m} = slot_rest[max(groups[{g}, {m}], 0)]")  # fmt: skip
    L += ["    for blk in range((P + BLOCK - 1) // BLOCK):",
          "        s = blk * BLOCK; n = min(BLOCK, P - s); f = scratch[blk]",
          "        if not ok[blk]:",
          "            _block_springs(X, V, run_ptr, runs, groups, bits, slot_rest, rest_tab,",
          "                           kscale_tab, k, b, blk, s, n, f, False, True, FT, ZERO, ONE,",
          "                           TINY)",
          "            continue",
          "        for i in range(n):",
          "            f[0, i] = ZERO; f[1, i] = ZERO; f[2, i] = ZERO",
          "        for r in range(seg_ptr[blk], seg_ptr[blk + 1]):",
          "            i0 = np.int64(segs[r, 0]); nch = np.int64(segs[r, 1]) // 16",
          "            lo = np.int64(segs[r, 2]); hi = np.int64(segs[r, 3])"]  # fmt: skip
    L += [f"            o{g}{m} = np.int64(segs[r, {4 + 3 * g + m}])" for g in range(G)
          for m in range(3)]  # fmt: skip
    L += ["            for c in range(nch):",
          "                for ll in range(16):",
          "                    i = i0 + c * 16 + ll; q = np.uintp(i); p = np.uintp(s + i)",
          "                    inr = FT((i >= lo) & (i < hi)); bp = bits[p]",
          "                    x0 = X1[p]; y0 = X1[p + P1]; z0 = X1[p + P2]",
          "                    u0 = V1[p]; v0 = V1[p + P1]; w0 = V1[p + P2]",
          "                    ax = f[0, q]; ay = f[0, q + B1]; az = f[0, q + B2]"]  # fmt: skip
    for g in range(G):
        for m in range(3):
            L += [f"                    j = np.uintp(s + i + o{g}{m})",
                  "                    dx = X1[j] - x0; dy = X1[j + P1] - y0; dz = X1[j + P2] - z0",
                  "                    inv_l = ONE / np.sqrt(max(dx * dx + dy * dy + dz * dz,"
                  " TINY))",
                  f"                    fs = k * (ONE - L{g}{m} * inv_l)",
                  "                    fs += (b * ((V1[j] - u0) * dx + (V1[j + P1] - v0) * dy"
                  " + (V1[j + P2] - w0) * dz) * inv_l * inv_l)",
                  f"                    fs *= inr * FT((bp >> S{g}{m}) & 1)"]  # fmt: skip
            op = "=" if m == 0 else "+="
            L.append(f"                    fx {op} fs * dx; fy {op} fs * dy; fz {op} fs * dz")
        L.append("                    ax += fx; ay += fy; az += fz")
    L.append("                    f[0, q] = ax; f[0, q + B1] = ay; f[0, q + B2] = az")
    ns = dict(np=np, BLOCK=BLOCK, FT=FT, ZERO=ZERO, ONE=ONE, TINY=TINY,
              _block_springs=_block_springs)  # fmt: skip
    exec("\n".join(L), ns)  # noqa: S102 - a benchmark's generated kernel
    return njit(**OPTS)(ns["ker_nine"])


def segments(P: int, run_ptr, runs, G: int):
    """Greedy segments of every block: maximal stretches in which each group's particles with
    springs lie in one run (so each member has one offset), widened like runs; ``ok[blk]``:
    every segment of the block could be widened to whole 16-lane vectors."""
    nblk = (P + BLOCK - 1) // BLOCK
    ptr, rows, ok = [0], [], np.ones(nblk, np.bool_)
    for blk in range(nblk):
        s, n = blk * BLOCK, min(BLOCK, P - blk * BLOCK)
        rid = np.full((G, n), -1)
        for g in range(G):
            for r in range(run_ptr[blk * G + g], run_ptr[blk * G + g + 1]):
                rid[g, runs[r, 2] : runs[r, 3]] = r
        a = 0
        while a < n:
            if (rid[:, a] < 0).all():
                a += 1
                continue
            cur, b, last = rid[:, a].copy(), a, a
            while b < n and all(rid[g, b] < 0 or cur[g] < 0 or rid[g, b] == cur[g]
                                for g in range(G)):  # fmt: skip
                cur = np.where(rid[:, b] >= 0, rid[:, b], cur)
                last = b if (rid[:, b] >= 0).any() else last
                b += 1
            offs = [int(v) for g in range(G) for v in (runs[cur[g], 4:7] if cur[g] >= 0 else
                                                        (0, 0, 0))]  # fmt: skip
            c0, c1 = _widen(s, n, a, last + 1, max([0] + [-o for o in offs]),
                            min([P - 1] + [P - 1 - o for o in offs]), 16)  # fmt: skip
            ok[blk] &= (c1 - c0) % 16 == 0
            rows.append([c0, c1 - c0, a, last + 1, *offs])
            a = last + 1
        ptr.append(len(rows))
    return np.array(ptr, np.int32), np.array(rows, np.int32), ok


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    numba.set_num_threads(1)
    threads.ADAPTIVE_THREADS = False
    eff = Effects(gravity=GRAVITY, spring_damping=True, floor=Floor())
    scenes = {"bunny 40": mesh_scene("bunny", 40, volume=False),
              "sphere 40": mesh_scene("sphere", 40, volume=False),
              "block 24^3": block_scene(24, effects=eff)}  # fmt: skip
    cases, ker_nine = {}, None
    rng = np.random.default_rng(1)
    for name, scene in scenes.items():
        sim = Simulator(scene)
        m, a = sim.model, sim._arrays
        X = sim.state.x + rng.normal(0, 0.003, sim.state.x.shape).astype(m.dtype)
        V = rng.normal(0, 0.2, X.shape).astype(m.dtype)
        top = m.topology
        G = top[2].shape[0]
        nine = segments(X.shape[1], top[0], top[1], G)
        ker_nine = ker_nine or nine_kernel(G)
        outs = []
        for ker in (ker_runs, ker_nine):
            sc = np.zeros_like(a.scratch)
            cases[name, ker] = (X, V, *top, a.c[kn.C_K], a.c[kn.C_B], sc, nine)
            ker(*cases[name, ker])
            outs.append(sc)
        print(f"{name}: {len(top[1])} runs, {len(nine[1])} segments, {int((~nine[2]).sum())} "
              f"blocks on the run loop, bit-identical: {np.array_equal(*outs)}",
              flush=True)  # fmt: skip
    best = {key: np.inf for key in cases}
    for _ in range(args.rounds):
        for key, call in cases.items():
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                key[1](*call)
                best[key] = min(best[key], time.perf_counter() - t0)
    for name in scenes:
        t0, t1 = 1e3 * best[name, ker_runs], 1e3 * best[name, ker_nine]
        print(f"{name}: run loops {t0:.4f} ms, nine groups a pass {t1:.4f} ms ({t0 / t1:.2f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
