"""The golden runs: every bundled scene and the default bunny scene x every integrator, plus one
scripted session per integrator (a push, a cut, a neighbourhood and a parameter change, a global
force, a reset). ``scripts/record_golden.py`` records their outputs into ``tests/golden/``;
``tests/test_golden.py`` replays them and requires floating-point identical results.

Only the public Simulator API is used here, so the runs survive restructurings of the physics.
Results depend on the CPU (the kernels use fastmath, so LLVM may contract and vectorise
differently per instruction set): the recording stores the host CPU name and features, and the
test skips with that reason on another CPU (re-record there on the base commit to compare).
"""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np

INTEGRATORS = ("semi-implicit-euler", "verlet", "rk4", "implicit-euler")
FRAMES = 20


def cpu_signature() -> str:
    import llvmlite.binding as llvm
    import numba

    features = llvm.get_host_cpu_features().flatten()
    return f"{llvm.get_host_cpu_name()}|{features}|{numba.__version__}"


def _scenes() -> dict:
    from softbody_server.assets import bundled_scenes
    from softbody_server.scene import default_scene, load_scene

    scenes = {name: load_scene(name) for name in bundled_scenes()}
    # the poke starts at 0.8 s: move it into the recorded window
    poke = scenes["poke_bunny"]
    poke.effects.forces = [
        dataclasses.replace(f, start=0.05, stop=0.12) for f in poke.effects.forces
    ]
    scenes["default_bunny"] = default_scene("bunny")
    return scenes


ROWS = 200  # rows kept verbatim (the rest is checked through a hash: small golden files)


def _digest(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    head = f"{a.dtype.str}{a.shape}".encode()
    return np.frombuffer(hashlib.sha256(head + a.tobytes()).digest(), np.uint8)


def _put(out: dict, key: str, a: np.ndarray) -> None:
    a = np.array(a, copy=True)
    out[f"{key}.head"] = a[:ROWS]
    out[f"{key}.sha256"] = _digest(a)


def _snapshot(sim, tag: str, out: dict) -> None:
    _put(out, f"{tag}/positions", sim.positions)
    _put(out, f"{tag}/velocities", sim.velocities)
    verts, normals = sim.mesh_vertices()
    _put(out, f"{tag}/vertices", verts)
    _put(out, f"{tag}/normals", normals)
    _put(out, f"{tag}/particle_stress", sim.particle_stress())
    out[f"{tag}/visible_faces.sha256"] = _digest(sim.visible_faces())
    out[f"{tag}/springs.sha256"] = _digest(sim.model.springs)
    out[f"{tag}/time"] = np.array(sim.time)


def plain_run(scene_name: str, integrator: str) -> dict:
    from softbody_server.physics.simulator import Simulator

    scene = _scenes()[scene_name].with_changes(integrator=integrator)
    sim = Simulator(scene)
    out: dict = {}
    sim.step(FRAMES)
    _snapshot(sim, "end", out)
    return out


def scripted_run(integrator: str) -> dict:
    """The default bunny: push, cut, neighbourhood change, parameter change, wind, reset."""
    from softbody_server.physics.simulator import Simulator
    from softbody_server.scene import default_scene

    sim = Simulator(default_scene("bunny").with_changes(integrator=integrator))
    out: dict = {}
    P = sim.model.particle_count
    sim.step(4)
    top = np.argsort(sim.model.rest_positions[:, 1])[-40:]
    sim.set_local_force(top, (0.3, 0.2, -0.1))
    sim.step(4)
    _snapshot(sim, "push", out)
    sim.clear_local_force()
    sim.cut(np.arange(P // 3, P // 3 + 30))
    sim.step(4)
    _snapshot(sim, "cut", out)
    sim.set_params(neighbours=18)
    sim.step(4)
    _snapshot(sim, "neighbours", out)
    sim.set_params(stiffness=800.0, damping=0.2, drag=0.01)
    sim.set_global_force((0.001, 0.0, 0.0))
    sim.step(4)
    _snapshot(sim, "params", out)
    sim.reset()
    sim.step(4)
    _snapshot(sim, "reset", out)
    return out


def runs() -> dict:
    """Run name -> callable returning the outputs ``{key: array}``."""
    table = {}
    for scene in _scenes():
        for integ in INTEGRATORS:
            table[f"{scene}.{integ}"] = lambda s=scene, i=integ: plain_run(s, i)
    for integ in INTEGRATORS:
        table[f"scripted.{integ}"] = lambda i=integ: scripted_run(i)
    return table
