"""How far a click dents and moves the default bunny, for a range of push strengths, balanced
(a click now: no net force or torque) and plain (a click before: the force alone).

The bunny ``softbody serve`` starts with is settled on the floor; the viewer's default click
(its pick rule at the default radius, along the default camera's centre ray, for 0.3 s) is
compared frame by frame with an unpushed twin from the same state. Printed per mode and
strength [N per particle]: the peak deformation as a percentage of the size (the picked patch
against the best rigid fit of the whole body, ``DefaultClick.deformation``, minus the unpushed
twin's) and after 1.5 s (spring-back), the static closed form ``F / k_patch``, the clicked
patch's peak displacement against the twin and after 1.5 s, and the body's displacement (its
centre of mass against the twin's: peak and after 1.5 s), its turn after 1.5 s and the
substeps per frame while the push is on (``force_strength`` is set to the strength, as the
viewer's slider does: the contact substeps follow the push's acceleration).
``--frames N`` pushes for N frames instead of the click's 0.3 s (a short strong pulse),
``--integrator`` picks the integrator, ``--direction horizontal`` pushes level (a camera at the
body's height) instead of along the default camera's ray.

    python scripts/bench_poke.py                       # old default 2.1 N and the new default
    python scripts/bench_poke.py --strengths 2.1 35 70 --modes balanced plain
    python scripts/bench_poke.py --integrator vbd --direction horizontal
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))


def main() -> None:
    from live import DefaultClick, rigid_residual

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--strengths", type=float, nargs="+", default=None,
                    help="[N per particle] (default: 2.1, old; the new default)")  # fmt: skip
    ap.add_argument("--modes", nargs="+", default=["balanced", "plain"],
                    choices=["balanced", "plain"])  # fmt: skip
    ap.add_argument("--resolution", type=int, default=10)
    ap.add_argument("--frames", type=int, default=None, help="push for this many frames")
    ap.add_argument("--integrator", default=None)
    ap.add_argument("--direction", default="view", choices=["view", "horizontal"])
    args = ap.parse_args()
    click = DefaultClick(args.resolution)
    sim, p, idx = click.sim, click.sim.params, click.picked
    if args.integrator:
        sim.set_params(integrator=args.integrator)
    if args.direction == "horizontal":
        click.direction = np.array([0.0, 0.0, -1.0])
    strengths = args.strengths or [2.1, click.strength]
    twin = click.run(0.0, args.frames)
    twin_deformation = click.deformation(twin)
    weight = sim.model.particle_count * p.particle_mass * float(np.linalg.norm(p.gravity))
    print(f"bunny resolution {args.resolution}: {sim.model.particle_count} particles, size "
          f"{click.size:.3f} m, weight {weight:.1f} N; {len(idx)} particles picked; default "
          f"strength {click.strength} N/particle; k_patch {click.k_patch:.0f} N/m")  # fmt: skip
    on = click.click_frames if args.frames is None else args.frames
    print(f"integrator {sim.integrator_in_use}, pushed for {on} frames of {p.dt} s, "
          f"direction {np.round(click.direction, 3)}")  # fmt: skip
    print(
        "mode      strength [N]  total/weight  deformation peak / 1.5 s [%]  F/k_patch [%]  "
        "patch peak / 1.5 s [%]  body peak / 1.5 s [%]  turn [deg]  substeps  watchdog"
    )
    for mode in args.modes:
        for s in strengths:
            pushed = click.run(s, args.frames, balanced=mode == "balanced")
            tripped = click.sim.paused
            sim.set_local_force(idx, s * click.direction, balanced=mode == "balanced")
            substeps = sim.substep_count()
            sim.clear_local_force()
            moved = click.moved(pushed, twin)
            deformation = click.deformation(pushed) - twin_deformation
            body = np.linalg.norm((pushed - twin).mean(axis=1), axis=1) / click.size
            rot = rigid_residual(pushed[-1], twin[-1])[1]
            turn = np.degrees(np.arccos(np.clip((np.trace(rot) - 1) / 2, -1, 1)))
            print(
                f"{mode:8s}  {s:12.2f}  {s * len(idx) / weight:12.2f}  "
                f"{100 * deformation.max():14.2f} / {100 * deformation[-1]:5.2f}     "
                f"{100 * click.predicted_dent(s) / click.size:13.2f}  "
                f"{100 * moved.max():11.2f} / {100 * moved[-1]:5.2f}   "
                f"{100 * body.max():10.2f} / {100 * body[-1]:5.2f}   {turn:10.2f}  "
                f"{substeps:8d}  {'tripped' if tripped else 'ok'}"
            )


if __name__ == "__main__":
    main()
