"""What a scene calls for: bodies, material, effects, integrator and time step (TOML).

A scene file declares everything the simulator needs; only the effects it names are simulated
(an absent effect is compiled out of the step). Bundled scenes: ``drop``, ``hanging``,
``stiff_block``, ``poke_bunny`` (``softbody_server/scenes/*.toml``).

Complete reference (every key optional unless marked; SI units, y is up)::

    name = "drop"                      # shown by the viewers; default: the file's stem

    [simulation]
    integrator = "semi-implicit-euler" # | "verlet" | "rk4" | "implicit-euler"
    dt = 0.01                          # frame step [s], 0 < dt <= 0.01 (physics runs at 1/dt Hz)
    substeps = "auto"                  # int >= 1, or "auto" (from 2 / omega_max, explicit only)
    duration = 3.0                     # default length of `softbody run` [s]
    verlet_friction = 0.01             # Verlet's f in (0, 1): velocity fraction lost per step
    precision = "float32"              # kernel arrays: "float32" | "float64"
    implicit_tolerance = 1e-3          # relative PCG residual (implicit-euler)
    implicit_max_iterations = 200

    [material]                         # one material for the scene (live-editable)
    stiffness = 500.0                  # spring constant k [N/m]            (> 0)
    damping = 0.5                      # spring damping b [N s/m] along the spring axis (>= 0)
    particle_mass = 0.01               # mass of every particle [kg]       (> 0)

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
    stiffness = 0.0                    # inversion; kappa [Pa], 0 = chosen from the material

    [[effects.pins]]                   # anchored particles (any of the selectors, combined: OR)
    above = 1.4                        # particles whose rest y [m] >= this
    # below = 0.1                      # rest y <= this
    # box = [[x0, y0, z0], [x1, y1, z1]]  # rest position inside the box [m]
    # indices = [0, 1, 2]              # explicit particle indices

    [effects.collisions]               # particle contacts: bodies, self, radius, stiffness,
    friction = 0.5                     # friction (every key: collision_scene.py)

    [[effects.forces]]                 # scripted local forces (e.g. a poke)
    force = [-2.0, 0.0, 0.0]           # [N] per selected particle
    start = 0.5                        # [s] switched on at this simulated time
    stop = 1.0                         # [s] and off here
    box = [[0.8, 0.0, 0.0], [2.0, 2.0, 2.0]]  # which particles (rest positions), or:
    # indices = [...]  /  above = ...  /  below = ...

    [[obstacles]]                      # colliders: plane, sphere, box, capsule, mesh; moving
    shape = "sphere"                   # (every key: collision_scene.py)
    centre = [0.0, 0.4, 0.0]
    radius = 0.3
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from softbody_server.collision_scene import parse_collisions
from softbody_server.errors import UserError

INTEGRATOR_NAMES = ("semi-implicit-euler", "verlet", "rk4", "implicit-euler")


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
    integrator: str = "semi-implicit-euler"
    dt: float = 0.01
    substeps: int | str = "auto"
    duration: float = 3.0
    verlet_friction: float = 0.01
    precision: str = "float32"
    implicit_tolerance: float = 1e-3
    implicit_max_iterations: int = 200
    obstacles: list = field(default_factory=list)  # collision_scene.ObstacleSpec ([[obstacles]])
    source: Path | None = None

    def with_changes(self, **changes) -> Scene:
        return replace(self, **changes)


# -- validation helpers ------------------------------------------------------------------------


class _Ctx:
    def __init__(self, where: str):
        self.where = where

    def fail(self, key: str, problem: str):
        raise UserError(f"{self.where}: {key}: {problem}")


def _take(table: dict, allowed: set[str], ctx: _Ctx, section: str) -> None:
    if not isinstance(table, dict):
        ctx.fail(section, "must be a table")
    for key in table:
        if key not in allowed:
            ctx.fail(
                f"{section}.{key}" if section else key,
                f"unknown key (allowed: {', '.join(sorted(allowed))})",
            )


def _num(v: Any, key: str, ctx: _Ctx, *, lo=None, hi=None, lo_open=False) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        ctx.fail(key, f"must be a number (got {v!r})")
    x = float(v)
    if not math.isfinite(x):
        ctx.fail(key, "must be finite")
    if lo is not None and (x < lo or (lo_open and x <= lo)):
        ctx.fail(key, f"must be {'>' if lo_open else '>='} {lo} (got {x:g})")
    if hi is not None and x > hi:
        ctx.fail(key, f"must be <= {hi} (got {x:g})")
    return x


def _int(v: Any, key: str, ctx: _Ctx, *, lo=None) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        ctx.fail(key, f"must be an integer (got {v!r})")
    if lo is not None and v < lo:
        ctx.fail(key, f"must be >= {lo} (got {v})")
    return int(v)


def _vec3(v: Any, key: str, ctx: _Ctx) -> tuple[float, float, float]:
    if not isinstance(v, list) or len(v) != 3:
        ctx.fail(key, f"must be a list of 3 numbers (got {v!r})")
    return tuple(_num(x, key, ctx) for x in v)  # type: ignore[return-value]


def _bool(v: Any, key: str, ctx: _Ctx) -> bool:
    if not isinstance(v, bool):
        ctx.fail(key, f"must be true or false (got {v!r})")
    return v


def _str(v: Any, key: str, ctx: _Ctx, choices=None) -> str:
    if not isinstance(v, str):
        ctx.fail(key, f"must be a string (got {v!r})")
    if choices is not None and v not in choices:
        ctx.fail(key, f"must be one of {', '.join(choices)} (got {v!r})")
    return v


def _selector(t: dict, section: str, ctx: _Ctx, extra: set[str] = frozenset()) -> Selector:
    _take(t, {"above", "below", "box", "indices"} | set(extra), ctx, section)
    sel = Selector()
    if "above" in t:
        sel.above = _num(t["above"], f"{section}.above", ctx)
    if "below" in t:
        sel.below = _num(t["below"], f"{section}.below", ctx)
    if "box" in t:
        b = t["box"]
        if not isinstance(b, list) or len(b) != 2:
            ctx.fail(f"{section}.box", "must be [[x0, y0, z0], [x1, y1, z1]]")
        lo = _vec3(b[0], f"{section}.box", ctx)
        hi = _vec3(b[1], f"{section}.box", ctx)
        if any(a > c for a, c in zip(lo, hi, strict=True)):
            ctx.fail(f"{section}.box", "first corner must be the lower one")
        sel.box = (lo, hi)
    if "indices" in t:
        idx = t["indices"]
        if not isinstance(idx, list):
            ctx.fail(f"{section}.indices", "must be a list of particle indices")
        sel.indices = tuple(_int(i, f"{section}.indices", ctx, lo=0) for i in idx)
    if sel.above is None and sel.below is None and sel.box is None and sel.indices is None:
        ctx.fail(section, "needs one of above, below, box, indices")
    return sel


def parse_scene(data: dict, *, where: str = "scene", base: Path | None = None) -> Scene:
    """Validate a scene dictionary (the parsed TOML); errors name the key."""
    ctx = _Ctx(where)
    _take(data, {"name", "simulation", "material", "bodies", "effects", "obstacles"}, ctx, "")
    scene = Scene(source=None)
    if "name" in data:
        scene.name = _str(data["name"], "name", ctx)
    sim = data.get("simulation", {})
    _take(
        sim,
        {"integrator", "dt", "substeps", "duration", "verlet_friction", "precision",
         "implicit_tolerance", "implicit_max_iterations"},
        ctx, "simulation",
    )  # fmt: skip
    if "integrator" in sim:
        scene.integrator = _str(sim["integrator"], "simulation.integrator", ctx, INTEGRATOR_NAMES)
    if "dt" in sim:
        scene.dt = _num(sim["dt"], "simulation.dt", ctx, lo=0, lo_open=True, hi=0.01)
    if "substeps" in sim:
        s = sim["substeps"]
        if s == "auto":
            scene.substeps = "auto"
        else:
            scene.substeps = _int(s, "simulation.substeps", ctx, lo=1)
    if "duration" in sim:
        scene.duration = _num(sim["duration"], "simulation.duration", ctx, lo=0, lo_open=True)
    if "verlet_friction" in sim:
        f = _num(sim["verlet_friction"], "simulation.verlet_friction", ctx, lo=0, hi=1)
        if f >= 1:
            ctx.fail("simulation.verlet_friction", "must be < 1")
        scene.verlet_friction = f
    if "precision" in sim:
        scene.precision = _str(
            sim["precision"], "simulation.precision", ctx, ("float32", "float64")
        )
    if "implicit_tolerance" in sim:
        scene.implicit_tolerance = _num(
            sim["implicit_tolerance"], "simulation.implicit_tolerance", ctx, lo=0, lo_open=True
        )
    if "implicit_max_iterations" in sim:
        scene.implicit_max_iterations = _int(
            sim["implicit_max_iterations"], "simulation.implicit_max_iterations", ctx, lo=1
        )

    mat = data.get("material", {})
    _take(mat, {"stiffness", "damping", "particle_mass"}, ctx, "material")
    m = Material()
    if "stiffness" in mat:
        m.stiffness = _num(mat["stiffness"], "material.stiffness", ctx, lo=0, lo_open=True)
    if "damping" in mat:
        m.damping = _num(mat["damping"], "material.damping", ctx, lo=0)
    if "particle_mass" in mat:
        m.particle_mass = _num(
            mat["particle_mass"], "material.particle_mass", ctx, lo=0, lo_open=True
        )
    scene.material = m

    bodies = data.get("bodies")
    if bodies is None:
        ctx.fail("bodies", "a scene needs at least one [[bodies]] entry")
    if not isinstance(bodies, list) or not bodies:
        ctx.fail("bodies", "must be a non-empty array of tables ([[bodies]])")
    scene.bodies = []
    for i, bt in enumerate(bodies):
        sec = f"bodies[{i}]"
        _take(
            bt,
            {"mesh", "block", "grid_size", "resolution", "neighbours", "voxelizer", "embedding",
             "size", "offset"},
            ctx, sec,
        )  # fmt: skip
        b = BodySpec()
        if ("mesh" in bt) == ("block" in bt):
            ctx.fail(sec, "needs exactly one of mesh or block")
        if "mesh" in bt:
            name = _str(bt["mesh"], f"{sec}.mesh", ctx)
            if base is not None and (base / name).is_file():
                name = str(base / name)
            b.mesh = name
        else:
            blk = bt["block"]
            if isinstance(blk, int) and not isinstance(blk, bool):
                blk = [blk, blk, blk]
            if not isinstance(blk, list) or len(blk) != 3:
                ctx.fail(f"{sec}.block", "must be an integer or [nx, ny, nz]")
            b.block = tuple(_int(v, f"{sec}.block", ctx, lo=1) for v in blk)  # type: ignore
        if "grid_size" in bt and "resolution" in bt:
            ctx.fail(sec, "give grid_size or resolution, not both")
        if "grid_size" in bt:
            b.grid_size = _num(bt["grid_size"], f"{sec}.grid_size", ctx, lo=0, lo_open=True, hi=1)
        if "resolution" in bt:
            b.resolution = _int(bt["resolution"], f"{sec}.resolution", ctx, lo=1)
        if "neighbours" in bt:
            n = _int(bt["neighbours"], f"{sec}.neighbours", ctx)
            if n not in (6, 18, 26):
                ctx.fail(f"{sec}.neighbours", f"must be 6, 18 or 26 (got {n})")
            b.neighbours = n
        if "voxelizer" in bt:
            b.voxelizer = _str(bt["voxelizer"], f"{sec}.voxelizer", ctx, ("raster", "raycast"))
        if "embedding" in bt:
            b.embedding = _str(bt["embedding"], f"{sec}.embedding", ctx, ("trilinear", "corner"))
        if "size" in bt:
            b.size = _num(bt["size"], f"{sec}.size", ctx, lo=0, lo_open=True)
        if "offset" in bt:
            b.offset = _vec3(bt["offset"], f"{sec}.offset", ctx)
        scene.bodies.append(b)

    eff = data.get("effects", {})
    _take(
        eff,
        {"gravity", "spring_damping", "drag", "velocity_clamp", "global_force", "floor", "pins",
         "forces", "volume", "collisions"},
        ctx, "effects",
    )  # fmt: skip
    e = Effects()
    if "gravity" in eff:
        e.gravity = _vec3(eff["gravity"], "effects.gravity", ctx)
    if "spring_damping" in eff:
        e.spring_damping = _bool(eff["spring_damping"], "effects.spring_damping", ctx)
    if "drag" in eff:
        e.drag = _num(eff["drag"], "effects.drag", ctx, lo=0)
    if "velocity_clamp" in eff:
        e.velocity_clamp = _num(eff["velocity_clamp"], "effects.velocity_clamp", ctx, lo=0)
    if "global_force" in eff:
        e.global_force = _vec3(eff["global_force"], "effects.global_force", ctx)
    if "floor" in eff:
        ft = eff["floor"]
        _take(ft, {"height", "friction", "restitution"}, ctx, "effects.floor")
        fl = Floor()
        if "height" in ft:
            fl.height = _num(ft["height"], "effects.floor.height", ctx)
        if "friction" in ft:
            fl.friction = _num(ft["friction"], "effects.floor.friction", ctx, lo=0)
        if "restitution" in ft:
            fl.restitution = _num(ft["restitution"], "effects.floor.restitution", ctx, lo=0, hi=1)
        e.floor = fl
    if "volume" in eff:
        vt = eff["volume"]
        if not isinstance(vt, dict):
            ctx.fail("effects.volume", "must be a table ([effects.volume])")
        _take(vt, {"stiffness"}, ctx, "effects.volume")
        e.volume = Volume()
        if "stiffness" in vt:
            e.volume.stiffness = _num(vt["stiffness"], "effects.volume.stiffness", ctx, lo=0)
    pins = eff.get("pins", [])
    if not isinstance(pins, list):
        ctx.fail("effects.pins", "must be an array of tables ([[effects.pins]])")
    e.pins = [_selector(p, f"effects.pins[{i}]", ctx) for i, p in enumerate(pins)]
    forces = eff.get("forces", [])
    if not isinstance(forces, list):
        ctx.fail("effects.forces", "must be an array of tables ([[effects.forces]])")
    for i, ft in enumerate(forces):
        sec = f"effects.forces[{i}]"
        if not isinstance(ft, dict):
            ctx.fail(sec, "must be a table")
        if "force" not in ft:
            ctx.fail(f"{sec}.force", "missing (the force [N] per particle)")
        sel_keys = {k: v for k, v in ft.items() if k not in ("force", "start", "stop")}
        sel = _selector(sel_keys, sec, ctx)
        start = _num(ft.get("start", 0.0), f"{sec}.start", ctx, lo=0)
        stop = _num(ft.get("stop", math.inf), f"{sec}.stop", ctx) if "stop" in ft else math.inf
        if stop <= start:
            ctx.fail(f"{sec}.stop", f"must be after start ({start:g} s)")
        e.forces.append(ScriptedForce(_vec3(ft["force"], f"{sec}.force", ctx), start, stop, sel))
    scene.effects = e
    e.collisions, scene.obstacles = parse_collisions(data, where=where, base=base)
    return scene


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene TOML file, or a bundled scene by name (``drop``, ...)."""
    from softbody_server.assets import bundled_scenes

    p = Path(path)
    if not p.is_file():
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
    scene = parse_scene(data, where=str(p), base=p.parent)
    if "name" not in data:
        scene.name = p.stem
    scene.source = p
    return scene


def default_scene(
    mesh: str | Path = "bunny",
    *,
    grid_size: float | None = None,
    resolution: int | None = None,
    neighbours: int = 26,
    voxelizer: str = "raster",
    embedding: str = "trilinear",
    floor: bool = True,
    **unknown,
) -> Scene:
    """The scene the viewers start with: one body dropped under gravity on a floor."""
    if unknown:
        raise UserError(
            f"unknown body option {sorted(unknown)[0]!r} (allowed: grid_size, resolution, "
            "neighbours, voxelizer, embedding, floor)"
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
        effects=Effects(gravity=(0.0, -9.81, 0.0), floor=Floor() if floor else None),
    )
