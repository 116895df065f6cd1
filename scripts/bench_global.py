"""How high a global lift pulse throws the default bunny and how much press down squashes it,
at the global force's default strength (``runtime.push.global_strength``: 1.5 times the
particle weight) and, for comparison, at the push strength (what the global force used before
it had its own strength).

The bunny ``softbody serve`` starts with is settled on the floor first (as in
``scripts/bench_poke.py``). Lift: the force up on every particle for ``--seconds`` (the
viewer's pulse, 0.35 s; a key's first press lasts 0.8 s), then released; printed: the centre
of mass's peak rise [m] against the closed form ``(a - g) t^2 / 2 + ((a - g) t)^2 / (2 g)``
(floor and springs aside), its speed at release, and the centre of mass's acceleration while
the force is on (from a quadratic fit, after the body has left the floor) against
``F / m - g``. Press: the force down for 2 s; printed: the body's height (its extent along y)
against the settled body's, the mean over the last 0.5 s.

    python scripts/bench_global.py
    python scripts/bench_global.py --seconds 0.8 --strengths 0.15 35
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))


def main() -> None:
    from live import DefaultClick

    from softbody_server.runtime.push import global_strength

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--strengths",
        type=float,
        nargs="+",
        default=None,
        help="global force [N per particle] (default: the default and the push's)",
    )
    ap.add_argument("--seconds", type=float, default=0.35, help="the lift pulse [s]")
    ap.add_argument("--resolution", type=int, default=None)
    args = ap.parse_args()  # fmt: skip
    click = DefaultClick(args.resolution)
    sim, p = click.sim, click.sim.params
    m, g = p.particle_mass, float(np.linalg.norm(p.gravity))
    default = global_strength(m)
    strengths = args.strengths or [default, click.strength]
    print(f"bunny: {sim.model.particle_count} particles of {m} kg, size {click.size:.3f} m, "
          f"g {g:.2f} m/s^2, dt {p.dt} s, integrator {sim.integrator_in_use}; default global "
          f"strength {default} N/particle, push strength {click.strength} N/particle")  # fmt: skip
    for s in strengths:
        lift = Lift(click, s, args.seconds)
        a = s / m - g
        t = lift.frames * p.dt
        closed = a * t * t / 2 + (a * t) ** 2 / (2 * g) if g > 0 else float("inf")
        peak = "peak rise" if lift.reached else "still rising after 4 s, at"
        print(f"lift {s:g} N ({s / (m * g):.2f} g) for {t:.2f} s: {peak} {lift.peak:.3f} m "
              f"(closed form {closed:.3f} m), speed at release {lift.speed:.2f} m/s "
              f"(closed form {a * t:.2f}), acceleration while on {lift.accel:.3f} m/s^2 "
              f"(F/m - g {a:.3f})")  # fmt: skip
    for s in strengths[:1]:
        h0, h = press(click, s)
        print(f"press {s:g} N ({s / (m * g):.2f} g, {1 + s / (m * g):.2f} weights on the floor):"
              f" height {h:.4f} m against {h0:.4f} m settled: {100 * (h0 - h) / h0:.2f} % "
              f"lower")  # fmt: skip


class Lift:
    """The settled bunny lifted by ``strength`` [N per particle] for ``seconds``."""

    def __init__(self, click, strength: float, seconds: float):
        sim = click.sim
        dt = sim.params.dt
        self.frames = round(seconds / dt)
        sim.set_state(positions=click.rest, velocities=click.velocities)
        sim.paused = False
        y0 = float(click.rest[:, 1].mean())
        sim.set_global_force(np.array([0.0, strength, 0.0]))
        ys, vs = [], []
        for frame in range(self.frames + 400):
            if frame == self.frames:
                sim.set_global_force(np.zeros(3))
            sim.step()
            ys.append(float(np.asarray(sim.positions)[:, 1].mean()) - y0)
            vs.append(float(np.asarray(sim.velocities)[:, 1].mean()))
            if frame > self.frames and vs[-1] < 0:
                break
        self.peak, self.speed = max(ys), vs[self.frames - 1]
        self.reached = vs[-1] < 0  # else still rising after 4 s
        # the acceleration: a quadratic fit over the second half of the pulse (off the floor)
        t = dt * np.arange(1, self.frames + 1)
        half = slice(self.frames // 2, self.frames)
        self.accel = 2 * float(np.polyfit(t[half], np.array(ys[: self.frames])[half], 2)[0])


def press(click, strength: float) -> tuple[float, float]:
    """The settled body's height and its mean height over the last 0.5 s of 2 s pressed down
    with ``strength`` [N per particle]."""
    sim = click.sim
    sim.set_state(positions=click.rest, velocities=click.velocities)
    sim.paused = False
    sim.set_global_force(np.array([0.0, -strength, 0.0]))
    frames = round(2.0 / sim.params.dt)
    heights = []
    for _ in range(frames):
        sim.step()
        y = np.asarray(sim.positions)[:, 1]
        heights.append(float(y.max() - y.min()))
    sim.set_global_force(np.zeros(3))
    h0 = float(np.ptp(click.rest[:, 1]))
    return h0, float(np.mean(heights[-round(0.5 / sim.params.dt) :]))


if __name__ == "__main__":
    main()
