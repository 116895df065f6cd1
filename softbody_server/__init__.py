"""softbody_server: real-time mass-spring soft bodies from any triangle mesh.

Data flows one way: mesh -> lattice -> model -> state -> frames -> viewers.
Viewers send commands back; they never touch the state. SI units (m, s, kg, N), y is up.
Arrays: ``P`` particles, ``S`` springs, ``V`` mesh vertices, ``F`` faces; float32 unless the
scene's ``precision`` is float64.

The public API (everything else is internal)::

    import softbody_server as sb

    scene = sb.load_scene("drop")             # a TOML file or a bundled scene name
    # or: sb.default_scene("bunny", resolution=12)   (a mesh dropped on a floor)
    sim = sb.Simulator(scene)
    sim.set_params(stiffness=800.0)           # live parameters: sb.SCHEMA (ranges, units)
    stats = sim.step(100)                     # 100 frames of params.dt [s] each (StepStats)
    x = sim.positions                         # (P, 3) [m]
    v = sim.velocities                        # (P, 3) [m/s]
    verts, normals = sim.mesh_vertices()      # (V, 3) float32 [m], (V, 3) float32 unit
    faces = sim.visible_faces()               # (F, 3) int32 vertex ids (cut cells hidden)
    stress = sim.particle_stress()            # (P,) float32, 1 = 10 % strain
    energy = sim.energy()    # {"kinetic", "spring", "gravity", "volume", "contact", "total"} [J]
    sim.set_local_force([0, 1], (0.0, 0.5, 0.0))   # [N] on each listed particle
    sim.set_global_force((0.01, 0.0, 0.0))    # [N] on every particle
    removed = sim.cut([2, 3])                 # particles removed (indices stay stable)
    sim.reset()                               # the initial state and topology

    body = sb.build_body("bunny", resolution=10)   # mesh -> voxels -> lattice -> attachment
    b = sb.ModelBuilder()                          # or build a model yourself:
    b.add_lattice(body.lattice, attachment=body.attachment, mesh=body.mesh)
    b.add_block((4, 4, 4), spacing=0.05, offset=(1.0, 0.5, 0.0))   # [m]
    b.set_floor(height=0.0, friction=0.5)          # y = height [m], Coulomb friction
    sim = sb.Simulator(model=b.finalize("float32"), params=sb.Params(gravity=(0, -9.81, 0)),
                       skin=b.skin())

    import tempfile                            # a recording a browser plays (or .html):
    folder = tempfile.mkdtemp()
    with sb.Recorder(f"{folder}/drop.viser", fps=30) as rec:
        for _ in range(100):
            sim.step()
            rec.capture(sim)
    sb.write_player(folder)   # viser's client: serve folder, open /?playbackPath=/drop.viser

Errors a user can cause raise :class:`UserError` with a one-line message. Options are
keyword-only wherever there are several (``build_body``, ``default_scene``,
``Simulator(model=..., params=..., skin=...)``, ``ModelBuilder.add_*``, ``set_floor``,
``set_state``).
"""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = [
    "SCHEMA",
    "ModelBuilder",
    "Params",
    "Recorder",
    "Simulator",
    "UserError",
    "build_body",
    "default_scene",
    "load_scene",
    "write_player",
]

# name -> (module, attribute); imported on first use, so `import softbody_server` (and the CLI's
# start-up) does not load numba
_LAZY = {
    "SCHEMA": ("softbody_server.params", "SCHEMA"),
    "Params": ("softbody_server.params", "Params"),
    "Recorder": ("softbody_server.record", "Recorder"),
    "write_player": ("softbody_server.record", "write_player"),
    "ModelBuilder": ("softbody_server.physics.builder", "ModelBuilder"),
    "Simulator": ("softbody_server.physics.simulator", "Simulator"),
    "UserError": ("softbody_server.errors", "UserError"),
    "build_body": ("softbody_server.geometry.body", "build_body"),
    "default_scene": ("softbody_server.scene", "default_scene"),
    "load_scene": ("softbody_server.scene", "load_scene"),
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'softbody_server' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
