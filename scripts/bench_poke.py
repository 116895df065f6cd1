"""How far a click moves and dents the default bunny, for a range of push strengths.

The bunny ``softbody serve`` starts with is settled on the floor; the viewer's default click
(its pick rule at the default radius, along the default camera's centre ray, for 0.3 s) is
compared frame by frame with an unpushed twin from the same state. Printed per strength [N per
particle]: the clicked patch's peak displacement against the twin and after 1.5 s (does it
spring back, or did the body slide or tip over?), and the deformation alone (the rigid motion
fitted out, Kabsch) against the static closed form ``F / k_patch``, and the peak deformation
as a percentage of the size (the picked patch against the best rigid fit of the whole body,
``DefaultClick.deformation``, minus the unpushed twin's). ``--frames N`` pushes for N frames
instead of the click's 0.3 s (a short strong pulse), ``--integrator`` picks the integrator.

    python scripts/bench_poke.py [--strengths 1 1.5 2 2.1 2.5 2.8] [--resolution 10]
    python scripts/bench_poke.py --strengths 25 30 --frames 1 --integrator vbd
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))


def main() -> None:
    from live import DefaultClick

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--strengths", type=float, nargs="+", default=[1, 1.5, 2, 2.1, 2.5, 2.8])
    ap.add_argument("--resolution", type=int, default=10)
    ap.add_argument("--frames", type=int, default=None, help="push for this many frames")
    ap.add_argument("--integrator", default=None)
    args = ap.parse_args()
    click = DefaultClick(args.resolution)
    sim, p, idx = click.sim, click.sim.params, click.picked
    if args.integrator:
        sim.set_params(integrator=args.integrator)
    twin = click.run(0.0, args.frames)
    twin_deformation = click.deformation(twin)
    weight = sim.model.particle_count * p.particle_mass * float(np.linalg.norm(p.gravity))
    print(f"bunny resolution {args.resolution}: {sim.model.particle_count} particles, size "
          f"{click.size:.3f} m, weight {weight:.1f} N; {len(idx)} particles picked; default "
          f"strength {click.strength} N/particle; k_patch {click.k_patch:.0f} N/m")  # fmt: skip
    on = click.click_frames if args.frames is None else args.frames
    print(f"integrator {sim.integrator_in_use}, pushed for {on} frames of {p.dt} s")
    print(
        "strength [N]  total/weight  patch peak [%]  after 1.5 s [%]  deformation [mm]  "
        "F/k_patch [mm]  peak deformation [%]  watchdog"
    )
    for s in args.strengths:
        pushed = click.run(s, args.frames)
        tripped = click.sim.paused
        moved = click.moved(pushed, twin)
        deformation = (click.deformation(pushed) - twin_deformation).max()
        print(
            f"{s:12.2f}  {s * len(idx) / weight:12.2f}  {100 * moved.max():14.2f}  "
            f"{100 * moved[-1]:15.2f}  {1e3 * click.dent(pushed, twin):16.2f}  "
            f"{1e3 * click.predicted_dent(s):14.2f}  {100 * deformation:20.2f}  "
            f"{'tripped' if tripped else 'ok'}"
        )


if __name__ == "__main__":
    main()
