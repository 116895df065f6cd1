"""Bit-identity check of the step across code versions: run a matrix of scenes, save or compare.

Each case steps a bundled mesh (or a block) with the scene effects named in the case for
``--frames`` frames and records every particle's position and velocity. ``--save FILE`` writes
them; ``--against FILE`` recomputes them with the code on ``sys.path`` and compares each case with
``np.array_equal`` (positions and velocities). Run it once with the old code's checkout first on
``PYTHONPATH`` (``--save``) and once with the new (``--against``):

    PYTHONPATH=/path/to/old python scripts/check_identical.py --save old.npz
    PYTHONPATH=$PWD python scripts/check_identical.py --against old.npz

The mesh cases take ``default_scene``, which has ``[effects.volume]`` on; the ``no-volume``
cases check the paths without it. Only the public simulator API is used, so any version of the
package can produce the file.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from softbody_server.physics.simulator import Simulator
from softbody_server.scene import Effects, Floor, Material, Scene, Selector, default_scene


def cases(quick: bool):
    meshes = ("bunny", "torus", "sphere") if not quick else ("bunny",)
    for mesh in meshes:
        for res in (10, 24):
            for nb in (6, 18, 26):
                yield f"{mesh}{res}-n{nb}-default", dict(mesh=mesh, res=res, nb=nb)
        yield f"{mesh}24-n26-springs-only", dict(mesh=mesh, res=24, nb=26, damping=False,
                                                 gravity=None, floor=None)  # fmt: skip
        yield f"{mesh}24-n26-no-volume", dict(mesh=mesh, res=24, nb=26, volume=None)
        yield f"{mesh}24-n26-pins-local-force", dict(mesh=mesh, res=24, nb=26, pins=True,
                                                     local=True)  # fmt: skip
        yield f"{mesh}16-n18-cut", dict(mesh=mesh, res=16, nb=18, cut=True, local=True)
        for integ in ("verlet", "rk4"):
            yield f"{mesh}12-n26-{integ}-pins", dict(mesh=mesh, res=12, nb=26, integ=integ,
                                                     pins=True, local=True)  # fmt: skip
        yield f"{mesh}24-n26-all-effects-float64", dict(mesh=mesh, res=24, nb=26, pins=True,
                                                        local=True, drag=0.01, clamp=5.0,
                                                        precision="float64")  # fmt: skip
    yield "block13-n26", dict(block=13, nb=26)
    yield "block20-n26-pins", dict(block=20, nb=26, pins=True, local=True)


def build(c: dict) -> Simulator:
    if "block" in c:
        from softbody_server.scene import BodySpec

        n = c["block"]
        scene = Scene(name="b", bodies=[BodySpec(block=(n, n, n), size=0.1 * (n - 1),
                                                 neighbours=c["nb"], offset=(0.0, 0.05, 0.0))],
                      material=Material(), effects=Effects(gravity=(0.0, -9.81, 0.0),
                                                           floor=Floor()))  # fmt: skip
    else:
        scene = default_scene(c["mesh"], resolution=c["res"], neighbours=c["nb"])
    eff = scene.effects
    if c.get("damping") is False:
        eff.spring_damping = False
    if "gravity" in c and c["gravity"] is None:
        eff.gravity = (0.0, 0.0, 0.0)
    if "floor" in c and c["floor"] is None:
        eff.floor = None
    if "volume" in c and c["volume"] is None:  # default_scene has [effects.volume] on
        eff.volume = None
    if c.get("pins"):
        eff.pins = [Selector(indices=(0, 1, 2, 5, 8))]
    eff.drag = c.get("drag", 0.0)
    eff.velocity_clamp = c.get("clamp", 0.0)
    scene.integrator = c.get("integ", "semi-implicit-euler")
    scene.precision = c.get("precision", "float32")
    return Simulator(scene)


def run(c: dict, frames: int) -> np.ndarray:
    sim = build(c)
    P = sim.model.particle_count
    if c.get("local"):
        sim.set_local_force(np.arange(0, P, 7), [0.3, 0.2, -0.1])
    out = []
    for f in range(frames):
        if c.get("cut") and f == frames // 2:
            sim.cut(np.arange(P // 3, P // 3 + max(P // 20, 1)))
        sim.step()
        out.append(np.asarray(sim.positions, np.float64).copy())
        out.append(np.asarray(sim.velocities, np.float64).copy())
    return np.stack(out[-2:])  # the last frame (earlier frames feed into it)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--save", metavar="FILE")
    ap.add_argument("--against", metavar="FILE")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--quick", action="store_true", help="the bunny and blocks only")
    args = ap.parse_args()
    if bool(args.save) == bool(args.against):
        ap.error("give exactly one of --save or --against")
    results = {}
    for name, c in cases(args.quick):
        results[name] = run(c, args.frames)
        print(f"{name:<40} {results[name].shape[1]:6d} particles", flush=True)
    if args.save:
        np.savez(args.save, **results)
        print(f"wrote {len(results)} cases to {args.save}")
        return 0
    ref = np.load(args.against)
    bad = 0
    for name, r in results.items():
        same = name in ref and ref[name].shape == r.shape and np.array_equal(ref[name], r)
        if not same:
            bad += 1
            d = np.abs(ref[name] - r).max() if name in ref and ref[name].shape == r.shape else None
            print(f"DIFFERS {name}: max |difference| {d}")
    print(f"{len(results) - bad} of {len(results)} cases bit-identical")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
