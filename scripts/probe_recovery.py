"""Does a mirrored block come back from *any* nearby start? (issue 12)

    python scripts/probe_recovery.py [--integrator implicit-euler] [--kappa 1e5] [--substeps 1]
                                     [--noise 1e-7 1e-5 1e-4 1e-3] [--seeds 20] [--frames 300]

The start of ``tests/test_volume.py::test_a_stiff_volume_term_is_treated_implicitly``: the
issue's 5x5x5 block mirrored through a plane (every cell inverted), ``[effects.volume]`` with
``kappa``, ``substeps`` per 10 ms frame (``"auto"`` for the explicit integrators), then
``frames`` frames. Seed 0 is that exact start; seeds 1.. add normal noise of ``noise`` metres
to every coordinate. Whether such a start recovers can be decided by round-off (a different
spring order flips it), so one start proves nothing: this counts, per noise level, the runs
that end tangled (shape error > 2 %), with each run's shape error and how many cells end with
an inverted corner (a negative determinant of a corner's three edge vectors: an hourglass
inversion that the cell's centre ``J`` does not see).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(HERE / "tests"))


def corner_inverted_cells(sim) -> int:
    """Cells with a negative corner determinant (edges towards +x, +y, +z at rest)."""
    x = np.asarray(sim.positions, np.float64)
    cells = np.asarray(sim.model.cells).reshape(-1, 8)
    alive = np.asarray(sim.model.cell_alive, bool)
    bad = np.zeros(cells.shape[0], bool)
    for k in range(8):
        e = [(x[cells[:, k ^ b]] - x[cells[:, k]]) * (1 - 2 * ((k & b) != 0)) for b in (1, 2, 4)]
        bad |= np.einsum("ij,ij->i", e[0], np.cross(e[1], e[2])) < 0
    return int((bad & alive).sum())


def run(integrator: str, kappa: float, substeps, noise: float, seed: int, frames: int):
    import test_volume as tv

    with tempfile.TemporaryDirectory() as tmp:
        sim = tv.block(Path(tmp), integrator)
    sim.set_params(substeps=substeps, volume_stiffness=kappa)
    x = np.asarray(sim.model.rest_positions, np.float64).copy()
    centre = x[:, 1].mean()
    x[:, 1] = 2 * centre - x[:, 1]
    if seed:
        x += np.random.default_rng(seed).normal(0.0, noise, x.shape)
    sim.set_state(positions=x, velocities=np.zeros_like(x))
    sim.step(frames)
    return tv.shape_error(sim), corner_inverted_cells(sim)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--integrator", default="implicit-euler")
    ap.add_argument("--kappa", type=float, default=1e5)
    ap.add_argument("--substeps", default="1", help='substeps per frame, or "auto"')
    ap.add_argument("--noise", type=float, nargs="+", default=[1e-7, 1e-5, 1e-4, 1e-3])
    ap.add_argument("--seeds", type=int, default=20, help="perturbed starts per noise level")
    ap.add_argument("--frames", type=int, default=300)
    args = ap.parse_args()
    sub = args.substeps if args.substeps == "auto" else int(args.substeps)
    total = bad = 0
    for noise in args.noise:
        seeds = range(0 if noise == args.noise[0] else 1, args.seeds + 1)
        errs, inv = [], []
        for seed in seeds:
            e, c = run(args.integrator, args.kappa, sub, noise, seed, args.frames)
            errs.append(e)
            inv.append(c)
        n = sum(e > 0.02 for e in errs)
        total += len(errs)
        bad += n
        shown = " ".join(f"{e:.3f}/{c}" for e, c in zip(errs, inv, strict=True))
        print(f"noise {noise:g} m: {n} of {len(errs)} tangled  (shape error/corner-inverted cells: "
              f"{shown})", flush=True)  # fmt: skip
    print(f"{args.integrator}, kappa {args.kappa:g} Pa, substeps {args.substeps}: {bad} of "
          f"{total} starts end tangled")  # fmt: skip


if __name__ == "__main__":
    main()
