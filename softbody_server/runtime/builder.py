"""Building a simulator for a source name, and warming it up: shared by every endpoint.

``resolve_source`` / ``default_builder`` turn what a user or a viewer names (a bundled mesh or
scene, a mesh or ``.toml`` path) into a :class:`~softbody_server.physics.Simulator`; an endpoint
decides first which names its clients may use. ``warm_up`` compiles what a viewer will switch on.
"""

from __future__ import annotations

import time
from pathlib import Path

from softbody_server.assets import is_file
from softbody_server.errors import UserError


def warm_up(simulator) -> float:
    """Compile the kernel variants a viewer switches to (a local push, a global force, a cut)
    and every output (:meth:`Simulator.warm_up`: on a throwaway simulator sharing the model, so
    this one is untouched); returns the seconds spent.

    The physics compiles one kernel per combination of active force terms on first use; without
    this the first click would stall the simulation thread for as long as that compile takes.
    Call it before the loop starts (or on the simulation thread).
    """
    t0 = time.perf_counter()
    simulator.warm_up()
    return time.perf_counter() - t0


def resolve_source(source) -> tuple[str, str]:
    """``("scene", path)`` for a ``.toml`` file or a bundled scene name, else ``("mesh", source)``
    (a mesh path or bundled mesh name; the mesh loader reports what is wrong with it)."""
    from softbody_server.assets import bundled_meshes, bundled_scenes

    text = str(source)
    scenes = bundled_scenes()
    if text.lower().endswith(".toml"):
        if is_file(text):
            return "scene", text
        if Path(text).stem in scenes:
            return "scene", str(scenes[Path(text).stem])
        raise UserError(
            f"{text}: no such scene file (bundled scenes: {', '.join(scenes) or 'none'})"
        )
    if text not in bundled_meshes() and not is_file(text) and text in scenes:
        return "scene", str(scenes[text])
    return "mesh", text


def default_builder(source: str, **options):
    """Build a :class:`~softbody_server.physics.Simulator` from a mesh (path or bundled name)
    or a scene (``.toml`` path or bundled scene name; ``options`` then do not apply)."""
    from softbody_server.physics.simulator import Simulator

    kind, target = resolve_source(source)
    if kind == "scene":
        from softbody_server.scene import load_scene

        return Simulator(load_scene(target))
    options = {k: v for k, v in options.items() if v is not None}
    return Simulator.from_mesh(target, **options)
