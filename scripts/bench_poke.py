"""How far a click moves and dents the default bunny, for a range of push strengths.

The bunny ``softbody serve`` starts with is settled on the floor; the viewer's default click
(its pick rule at the default radius, along the default camera's centre ray, for 0.3 s) is
compared frame by frame with an unpushed twin from the same state. Printed per strength [N per
particle]: the clicked patch's peak displacement against the twin and after 1.5 s (does it
spring back, or did the body slide or tip over?), and the deformation alone (the rigid motion
fitted out, Kabsch) against the static closed form ``F / k_patch``.

    python scripts/bench_poke.py [--strengths 1 1.5 2 2.1 2.5 2.8] [--resolution 10]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

sys.path.insert(0, "tests")


def main() -> None:
    from test_poke_strength import _rigid_residual

    from softbody_server.runtime.builder import default_builder
    from softbody_server.server.viewer.panel import pick_radius
    from softbody_server.server.viewer.picking import (
        CLICK_FORCE_SECONDS,
        PATCH_STIFFNESS,
        pick_particles,
        push_strength,
    )

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--strengths", type=float, nargs="+", default=[1, 1.5, 2, 2.1, 2.5, 2.8])
    ap.add_argument("--resolution", type=int, default=10)
    args = ap.parse_args()
    sim = default_builder("bunny", resolution=args.resolution)
    for _ in range(600):
        sim.step()
        if sim.max_speed() < 0.02:
            break
    rest = np.asarray(sim.positions, np.float64).copy()
    vel = np.asarray(sim.velocities, np.float64).copy()
    lo, hi = rest.min(axis=0), rest.max(axis=0)
    size, a, p = float((hi - lo).max()), sim.model.cell_size, sim.params
    default = push_strength(particle_count=sim.model.particle_count,
                            particle_mass=p.particle_mass, gravity=p.gravity,
                            stiffness=p.stiffness, cell_size=a, size=size)  # fmt: skip
    centre = (lo + hi) / 2
    eye = centre + [0.0, 0.5 * size, 1.9 * size]
    d = (centre - [0.0, 0.1 * size, 0.0]) - eye
    d /= np.linalg.norm(d)
    idx, _ = pick_particles(rest, np.asarray(sim.alive), eye, d, hit_radius=a,
                            radius=pick_radius(a))  # fmt: skip
    click = round(CLICK_FORCE_SECONDS / p.dt)
    k_patch = PATCH_STIFFNESS * p.stiffness * pick_radius(a) / a

    def run(force: float) -> np.ndarray:
        sim.set_state(positions=rest, velocities=vel)
        sim.paused = False
        if force:
            sim.set_local_force(idx, force * d)
        out = []
        for frame in range(click + 150):
            if frame == click:
                sim.clear_local_force()
            sim.step()
            out.append(np.asarray(sim.positions, np.float64).copy())
        return np.array(out)

    twin = run(0.0)
    weight = sim.model.particle_count * p.particle_mass * float(np.linalg.norm(p.gravity))
    print(f"bunny resolution {args.resolution}: {sim.model.particle_count} particles, size "
          f"{size:.3f} m, weight {weight:.1f} N; {len(idx)} particles picked; default strength "
          f"{default} N/particle; k_patch {k_patch:.0f} N/m")  # fmt: skip
    print(
        "strength [N]  total/weight  patch peak [%]  after 1.5 s [%]  deformation [mm]  "
        "F/k_patch [mm]"
    )
    for s in args.strengths:
        pushed = run(s)
        moved = np.linalg.norm((pushed - twin)[:, idx].mean(axis=1), axis=1) / size
        fits = [_rigid_residual(pushed[f], twin[f]) for f in range(click)]
        dent = max(float(res[idx].mean(axis=0) @ (rot @ d)) for res, rot in fits)
        print(
            f"{s:12.2f}  {s * len(idx) / weight:12.2f}  {100 * moved.max():14.2f}  "
            f"{100 * moved[-1]:15.2f}  {1e3 * dent:16.2f}  {1e3 * s * len(idx) / k_patch:14.2f}"
        )


if __name__ == "__main__":
    main()
