"""What a scene calls for: bodies, material, effects, integrator and time step (TOML).

A scene file declares everything the simulator needs; only the effects it names are simulated
(an absent effect is compiled out of the step). Bundled scenes: ``drop``, ``hanging``,
``stiff_block``, ``poke_bunny`` (``softbody_server/scenes/*.toml``).

Complete reference (every key optional unless marked; SI units, y is up; ranges and units of
every value: ``softbody_server.params.SCHEMA``)::

    name = "drop"                      # shown by the viewers; default: the file's stem

    [simulation]
    integrator = "auto"                # or one of params.INTEGRATORS (see the README)
    dt = 0.01                          # frame step [s], 1e-6 <= dt <= 0.01 (physics at 1/dt Hz)
    substeps = "auto"                  # 1..10000, or "auto" (from 2 / omega_max, explicit only)
    duration = 3.0                     # default length of `softbody run` [s]
    verlet_friction = 0.01             # Verlet's f in (0, 1): velocity fraction lost per step
    precision = "float32"              # kernel arrays: "float32" | "float64"
    implicit_tolerance = 1e-3          # relative PCG residual (implicit-euler)
    implicit_max_iterations = 200

    [material]                         # one material for the scene (live-editable)
    stiffness = 500.0                  # spring constant k [N/m]      (0, 1e8]
    damping = 0.5                      # spring damping b [N s/m] along the spring axis (>= 0)
    particle_mass = 0.01               # mass of every particle [kg] [1e-6, 1e4]

    [[bodies]]                         # at least one body
    mesh = "bunny"                     # bundled mesh name or a path (relative to the scene file)
    # block = [5, 5, 5]                # ... or a full block of particles instead of a mesh
    grid_size = 0.1                    # lattice cell edge in the normalised unit cube
    # resolution = 10                  # ... or cells along the longest side (not both)
    neighbours = 26                    # 6 | 18 | 26
    voxelizer = "raster"               # | "raycast"
    embedding = "trilinear"            # | "corner"
    size = 1.0                         # [m] edge of the unit cube the mesh is normalised into
                                       # (a block: its longest side, spacing = size / (n - 1))
    offset = [0.0, 0.5, 0.0]           # [m] translation of the body

    [effects]
    gravity = [0.0, -9.81, 0.0]        # [m/s^2]; absent or [0, 0, 0]: no gravity term
    spring_damping = true              # false drops the damping term (b = 0)
    drag = 0.0                         # linear air drag c [N s/m] per particle (> 0 enables)
    velocity_clamp = 0.0               # [m/s] per-particle speed limit (> 0 enables; thesis)
    global_force = [0.0, 0.0, 0.0]     # [N] on every particle

    [effects.floor]                    # a ground plane y = height with contact and friction
    height = 0.0                       # [m]
    friction = 0.5                     # Coulomb coefficient mu (>= 0)
    restitution = 0.0                  # normal bounce in [0, 1]

    [effects.volume]                   # inversion recovery: each cell resists volume change and
    stiffness = 0.0                    # inversion; kappa [Pa], 0 = 2 k / a from the material

    [[effects.pins]]                   # anchored particles (any of the selectors, combined: OR)
    above = 1.4                        # particles whose rest y [m] >= this
    # below = 0.1                      # rest y <= this
    # box = [[x0, y0, z0], [x1, y1, z1]]  # rest position inside the box [m]
    # indices = [0, 1, 2]              # explicit particle indices

    [[effects.forces]]                 # scripted local forces (e.g. a poke)
    force = [-2.0, 0.0, 0.0]           # [N] per selected particle
    start = 0.5                        # [s] switched on at this simulated time
    stop = 1.0                         # [s] and off here
    box = [[0.8, 0.0, 0.0], [2.0, 2.0, 2.0]]  # which particles (rest positions), or:
    # indices = [...]  /  above = ...  /  below = ...

    [effects.collisions]               # particle contacts: bodies, self, radius, stiffness,
    friction = 0.5                     # friction (every key: collision_scene.py)

    [[obstacles]]                      # colliders: plane, sphere, box, capsule, mesh; moving
    shape = "sphere"                   # (every key: collision_scene.py)
    centre = [0.0, 0.4, 0.0]
    radius = 0.3
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from softbody_server import params
from softbody_server.assets import is_file
from softbody_server.collision_scene import parse_collisions
from softbody_server.errors import UserError
from softbody_server.tables import COORD, Reader


@dataclass
class BodySpec:
    mesh: str | None = None  # bundled name or path; None for a block
    block: tuple[int, int, int] | None = None
    grid_size: float | None = None
    resolution: int | None = None
    neighbours: int = 26
    voxelizer: str = "raster"
    embedding: str = "trilinear"
    size: float = 1.0  # [m]
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # [m]


@dataclass
class Material:
    stiffness: float = 500.0  # [N/m]
    damping: float = 0.5  # [N s/m]
    particle_mass: float = 0.01  # [kg]


@dataclass
class Floor:
    height: float = 0.0  # [m]
    friction: float = 0.5
    restitution: float = 0.0


@dataclass
class Volume:
    """``[effects.volume]``: inversion recovery (see :mod:`softbody_server.physics.volume`)."""

    stiffness: float = 0.0  # kappa [Pa]; 0 = chosen from the material


@dataclass
class Selector:
    """Particles chosen by rest position or index (any match selects)."""

    above: float | None = None
    below: float | None = None
    box: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    indices: tuple[int, ...] | None = None


@dataclass
class ScriptedForce:
    force: tuple[float, float, float]
    start: float
    stop: float
    where: Selector


@dataclass
class Effects:
    gravity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    spring_damping: bool = True
    drag: float = 0.0
    velocity_clamp: float = 0.0
    global_force: tuple[float, float, float] = (0.0, 0.0, 0.0)
    floor: Floor | None = None
    volume: Volume | None = None
    collisions: Any = None  # collision_scene.Collisions ([effects.collisions]) or None
    pins: list[Selector] = field(default_factory=list)
    forces: list[ScriptedForce] = field(default_factory=list)


@dataclass
class Scene:
    name: str = "scene"
    bodies: list[BodySpec] = field(default_factory=lambda: [BodySpec(mesh="bunny")])
    material: Material = field(default_factory=Material)
    effects: Effects = field(default_factory=Effects)
    integrator: str = "auto"  # explicit while cheap enough, vbd for stiff scenes (solvers/auto.py)
    dt: float = 0.01
    substeps: int | str = "auto"
    duration: float = 3.0
    verlet_friction: float = 0.01
    precision: str = "float32"
    implicit_tolerance: float = 1e-3
    implicit_max_iterations: int = 200
    obstacles: list = field(default_factory=list)  # collision_scene.ObstacleSpec ([[obstacles]])
    source: Path | None = None
    extra: dict = field(default_factory=dict)  # schema values without a field here, by name

    def with_changes(self, **changes) -> Scene:
        return replace(self, **changes)


# -- validation (every value through params.SCHEMA) -------------------------------------------


def _keys(section: str) -> dict[str, str]:
    """Scene key -> schema name for the schema entries of one section (``material`` ...)."""
    prefix = f"{section}."
    return {
        p.scene[len(prefix) :]: name
        for name, p in params.SCHEMA.items()
        if p.scene and p.scene.startswith(prefix) and "." not in p.scene[len(prefix) :]
    }


def _section(table: dict, section: str, ctx: Reader, label: str | None = None, extra=()) -> dict:
    """The validated values of one section, by schema name (absent keys are left out)."""
    keys = _keys(section)
    ctx.take(table, set(keys) | set(extra), label or section)
    return {
        keys[k]: ctx.check(keys[k], v, f"{label or section}.{k}")
        for k, v in table.items()
        if k in keys
    }


def _selector(t: dict, section: str, ctx: Reader) -> Selector:
    ctx.take(t, {"above", "below", "box", "indices"}, section)
    sel = Selector()
    if "above" in t:
        sel.above = ctx.number(t["above"], f"{section}.above", **COORD)
    if "below" in t:
        sel.below = ctx.number(t["below"], f"{section}.below", **COORD)
    if "box" in t:
        b = t["box"]
        if not isinstance(b, list) or len(b) != 2:
            ctx.fail(f"{section}.box", "must be [[x0, y0, z0], [x1, y1, z1]]")
        lo = ctx.vector(b[0], f"{section}.box", **COORD)
        hi = ctx.vector(b[1], f"{section}.box", **COORD)
        if any(a > c for a, c in zip(lo, hi, strict=True)):
            ctx.fail(f"{section}.box", "first corner must be the lower one")
        sel.box = (lo, hi)
    if "indices" in t:
        idx = t["indices"]
        if not isinstance(idx, list):
            ctx.fail(f"{section}.indices", "must be a list of particle indices")
        sel.indices = tuple(
            ctx.call(params.integer, i, f"{section}.indices", lo=0, hi=params.MAX_INDEX)
            for i in idx
        )
    if sel.above is None and sel.below is None and sel.box is None and sel.indices is None:
        ctx.fail(section, "needs one of above, below, box, indices")
    return sel


def _body(bt: dict, sec: str, ctx: Reader, base: Path | None) -> BodySpec:
    if not isinstance(bt, dict):
        ctx.fail(sec, "must be a table")
    values = _section({k: v for k, v in bt.items() if k != "block"}, "bodies", ctx, sec)
    if ("mesh" in bt) == ("block" in bt):
        ctx.fail(sec, "needs exactly one of mesh or block")
    if "grid_size" in bt and "resolution" in bt:
        ctx.fail(sec, "give grid_size or resolution, not both")
    if "block" in bt:
        blk = bt["block"]
        if not isinstance(blk, list):
            blk = [blk, blk, blk]
        if len(blk) != 3:
            ctx.fail(f"{sec}.block", "must be an integer or [nx, ny, nz]")
        values["block"] = tuple(ctx.check("block", v, f"{sec}.block") for v in blk)
        n = math.prod(values["block"])
        if n > params.MAX_BLOCK_PARTICLES:
            ctx.fail(f"{sec}.block", f"{n} particles: at most {params.MAX_BLOCK_PARTICLES}")
    else:
        name = values["mesh"]
        if base is not None and is_file(base / name):
            values["mesh"] = str(base / name)
    return BodySpec(**values)


def _own(cls, values: dict, extra: dict) -> dict:
    """The values that are fields of ``cls``; the others go to ``extra`` (so a new parameter
    needs only its schema entry)."""
    names = {f.name for f in dataclasses.fields(cls)}
    extra.update({k: v for k, v in values.items() if k not in names})
    return {k: v for k, v in values.items() if k in names}


def _simulation(sim: dict, scene: Scene, ctx: Reader) -> None:
    values = _own(Scene, _section(sim, "simulation", ctx), scene.extra)
    for name, value in values.items():
        setattr(scene, name, value)
    if scene.duration / scene.dt > params.MAX_RUN_FRAMES:
        ctx.fail(
            "simulation.duration",
            f"{scene.duration:g} s at dt = {scene.dt:g} s is more than "
            f"{params.MAX_RUN_FRAMES} frames",
        )


def _effects(eff: dict, ctx: Reader, extra: dict) -> Effects:
    sections = ("floor", "volume", "collisions", "pins", "forces")
    e = Effects(**_own(Effects, _section(eff, "effects", ctx, extra=sections), extra))
    if "floor" in eff:
        fl = _section(eff["floor"], "effects.floor", ctx)
        e.floor = Floor(**{name.removeprefix("floor_"): v for name, v in fl.items()})
    if "volume" in eff:
        vol = _section(eff["volume"], "effects.volume", ctx)
        e.volume = Volume(**{name.removeprefix("volume_"): v for name, v in vol.items()})
    pins = eff.get("pins", [])
    if not isinstance(pins, list):
        ctx.fail("effects.pins", "must be an array of tables ([[effects.pins]])")
    e.pins = [_selector(p, f"effects.pins[{i}]", ctx) for i, p in enumerate(pins)]
    forces = eff.get("forces", [])
    if not isinstance(forces, list):
        ctx.fail("effects.forces", "must be an array of tables ([[effects.forces]])")
    for i, ft in enumerate(forces):
        e.forces.append(_scripted_force(ft, f"effects.forces[{i}]", ctx))
    return e


def _scripted_force(ft: Any, sec: str, ctx: Reader) -> ScriptedForce:
    if not isinstance(ft, dict):
        ctx.fail(sec, "must be a table")
    if "force" not in ft:
        ctx.fail(f"{sec}.force", "missing (the force [N] per particle)")
    sel_keys = {k: v for k, v in ft.items() if k not in ("force", "start", "stop")}
    sel = _selector(sel_keys, sec, ctx)
    start = ctx.number(ft.get("start", 0.0), f"{sec}.start", lo=0)
    stop = ctx.number(ft["stop"], f"{sec}.stop") if "stop" in ft else math.inf
    if stop <= start:
        ctx.fail(f"{sec}.stop", f"must be after start ({start:g} s)")
    force = ctx.check("global_force", ft["force"], f"{sec}.force")
    return ScriptedForce(force, start, stop, sel)


def parse_scene(data: dict, *, where: str = "scene", base: Path | None = None) -> Scene:
    """Validate a scene dictionary (the parsed TOML); errors name the key."""
    ctx = Reader(where)
    ctx.take(data, {"name", "simulation", "material", "bodies", "effects", "obstacles"}, "")
    scene = Scene(source=None)
    if "name" in data:
        if not isinstance(data["name"], str):
            ctx.fail("name", f"must be a string (got {data['name']!r:.40})")
        scene.name = data["name"]
    _simulation(data.get("simulation", {}), scene, ctx)
    material = _section(data.get("material", {}), "material", ctx)
    scene.material = Material(**_own(Material, material, scene.extra))
    bodies = data.get("bodies")
    if bodies is None:
        ctx.fail("bodies", "a scene needs at least one [[bodies]] entry")
    if not isinstance(bodies, list) or not bodies:
        ctx.fail("bodies", "must be a non-empty array of tables ([[bodies]])")
    scene.bodies = [_body(bt, f"bodies[{i}]", ctx, base) for i, bt in enumerate(bodies)]
    scene.effects = _effects(data.get("effects", {}), ctx, scene.extra)
    scene.effects.collisions, scene.obstacles = parse_collisions(data, where=where, base=base)
    return scene


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene TOML file, or a bundled scene by name (``drop``, ...)."""
    from softbody_server.assets import bundled_scenes

    p = Path(path)
    if not is_file(p):
        scenes = bundled_scenes()
        if str(path) in scenes:
            p = scenes[str(path)]
        elif p.suffix == ".toml" or p.parent != Path("."):
            raise UserError(f"{path}: no such scene file")
        else:
            raise UserError(
                f"{path}: no such scene file and no bundled scene of that name "
                f"(bundled: {', '.join(scenes) or 'none'})"
            )
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise UserError(f"{p}: not a UTF-8 text file") from None
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{p}: invalid TOML: {exc}") from None
    except RecursionError:
        raise UserError(f"{p}: invalid TOML: nested too deeply") from None
    scene = parse_scene(data, where=str(p), base=p.parent)
    if "name" not in data:
        scene.name = p.stem
    scene.source = p
    return scene


def _select(sel: Selector, rest) -> Any:
    """Boolean mask of particles a selector picks (by rest position [m] or index)."""
    from softbody_server.physics.builder import select

    return select(rest, **dataclasses.asdict(sel))


def build_model(scene: Scene):
    """The scene's bodies, pins and floor as :class:`~softbody_server.physics.builder.
    ModelBuilder` calls (meshes voxelised here, once); returns the builder."""
    import numpy as np

    from softbody_server.geometry.body import body_options, build_body
    from softbody_server.physics.builder import ModelBuilder

    builder = ModelBuilder()
    for i, spec in enumerate(scene.bodies):
        offset = np.asarray(spec.offset, float)
        if spec.block is not None:
            spacing = spec.size / max(max(spec.block) - 1, 1)
            builder.add_block(spec.block, spacing=spacing, neighbours=spec.neighbours,
                              offset=offset, name=f"block{i}")  # fmt: skip
            continue
        body = build_body(spec.mesh, **body_options(spec))
        builder.add_lattice(body.lattice, offset=offset, scale=spec.size,
                            name=Path(spec.mesh).stem, attachment=body.attachment,
                            mesh=body.mesh, source=body)  # fmt: skip
    rest = builder.rest_positions
    for sel in scene.effects.pins:
        builder.pin(_select(sel, rest))
    fl = scene.effects.floor
    if fl is not None:
        builder.set_floor(height=fl.height, friction=fl.friction, restitution=fl.restitution)
    if scene.effects.collisions is not None:
        builder.set_collisions(scene.effects.collisions)
    if scene.obstacles:
        from softbody_server.collision_scene import build_obstacles

        builder.set_obstacles(build_obstacles(scene.obstacles))
    return builder


def simulation_params(scene: Scene):
    """The scene's live parameters (:class:`softbody_server.params.Params`), by schema key:
    ``material.*`` / ``effects.*`` / ``simulation.*`` from their sections (or ``extra``),
    ``bodies.neighbours`` the largest of the bodies'; no spring damping means ``damping = 0``."""
    p = params.Params()
    tables = {"simulation": scene, "material": scene.material, "effects": scene.effects}
    for name, spec in params.SCHEMA.items():
        if not spec.live or spec.scene is None:
            continue
        section, key = spec.scene.split(".", 1)
        if section == "bodies":
            value = max(getattr(b, key) for b in scene.bodies)
        else:
            value = getattr(tables[section], key, scene.extra.get(name, spec.default))
        setattr(p, name, value)
    p.gravity = tuple(float(g) for g in p.gravity)
    vol = scene.effects.volume
    p.volume = vol is not None
    p.volume_stiffness = vol.stiffness if vol is not None else 0.0
    if not scene.effects.spring_damping:
        p.damping = 0.0
    return p


def scene_control(scene: Scene, model):
    """The scene's forces on ``model``: global force and scripted forces (with their masks)."""
    from softbody_server.physics.control import Control

    rest = model.rest_positions
    scripted = [(f, _select(f.where, rest)) for f in scene.effects.forces]
    return Control(model.particle_count, global_force=scene.effects.global_force,
                   scripted=scripted)  # fmt: skip


def build_simulation(scene: Scene) -> tuple:
    """What a :class:`~softbody_server.physics.simulator.Simulator` steps, from a scene:
    ``(model, params, control, skin, body)`` (``body``: the first mesh's geometry Body)."""
    if not isinstance(scene, Scene):
        raise UserError("Simulator needs a Scene (see softbody_server.scene.load_scene)")
    builder = build_model(scene)
    model = builder.finalize(scene.precision)
    control = scene_control(scene, model)
    return model, simulation_params(scene), control, builder.skin(), builder.sources[0]


def default_scene(
    mesh: str | Path = "bunny",
    *,
    grid_size: float | None = None,
    resolution: int | None = None,
    neighbours: int = 26,
    voxelizer: str = "raster",
    embedding: str = "trilinear",
    floor: bool = True,
    volume: bool = True,
    **unknown,
) -> Scene:
    """The scene the viewers start with: one body dropped under gravity on a floor, with
    inversion recovery (``volume``: the ``[effects.volume]`` term, material-chosen stiffness)."""
    if unknown:
        raise UserError(
            f"unknown body option {sorted(unknown)[0]!r} (allowed: grid_size, resolution, "
            "neighbours, voxelizer, embedding, floor, volume)"
        )
    if grid_size is not None and resolution is not None:
        raise UserError("give grid_size or resolution, not both")
    if grid_size is None and resolution is None:
        resolution = 10
    body = BodySpec(
        mesh=str(mesh),
        grid_size=grid_size,
        resolution=resolution,
        neighbours=neighbours,
        voxelizer=voxelizer,
        embedding=embedding,
        offset=(0.0, 0.3, 0.0),
    )
    return Scene(
        name=Path(str(mesh)).stem,
        bodies=[body],
        effects=Effects(
            gravity=(0.0, -9.81, 0.0),
            floor=Floor() if floor else None,
            volume=Volume() if volume else None,
        ),
    )
