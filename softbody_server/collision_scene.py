"""The scene's ``[effects.collisions]`` and ``[[obstacles]]`` (issue 10): parsing and building.

Reference (every key optional unless marked; SI units, y up)::

    [effects.collisions]        # absent: no collision term at all (bit-identical, zero cost)
    bodies = true               # particles of different bodies repel
    self = false                # particles of one body that are not lattice neighbours repel
    radius = 0.0                # [m] contact radius of a particle; 0 = 0.4 x the smallest lattice
                                #     spacing (contact distance 0.8 a; a / 4 lets bodies sink in)
    stiffness = 0.0             # [N/m] penalty stiffness; 0 = the material's spring stiffness
    friction = 0.5              # Coulomb coefficient between bodies (and obstacles' default)

    [[obstacles]]               # static or moving colliders; any number
    shape = "sphere"            # required: "plane" | "sphere" | "box" | "capsule" | "mesh"
    centre = [0.0, 0.4, 0.0]    # sphere / box [m]
    radius = 0.3                # sphere / capsule [m]
    half_extents = [..]         # box [m]; rotation = [w, x, y, z] (box, default identity)
    a = [..]  b = [..]          # capsule segment ends [m]
    point = [..]  normal = [..] # plane (normal: outward, any length)
    mesh = "torus"  size = 0.5  offset = [..]   # any mesh the loader reads (normalised into a
                                # cube of edge size, then moved by offset); static
    velocity = [0, -0.2, 0]     # [m/s] a moving obstacle, moving from start to stop [s]
    start = 0.0  stop = inf
    friction = 0.5              # default: [effects.collisions].friction, else 0.5

The physics: :mod:`softbody_server.physics.collide` (particle contacts) and
:mod:`softbody_server.physics.obstacles` (obstacles).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from softbody_server.errors import UserError
from softbody_server.tables import Reader


@dataclass
class Collisions:
    bodies: bool = True
    self_contacts: bool = False  # the scene's ``self``
    radius: float = 0.0  # [m]; 0 = from the lattice
    stiffness: float = 0.0  # [N/m]; 0 = from the material
    friction: float = 0.5


@dataclass
class ObstacleSpec:
    shape: str
    centre: tuple = (0.0, 0.0, 0.0)
    radius: float = 0.0
    half_extents: tuple = (0.0, 0.0, 0.0)
    rotation: tuple = (1.0, 0.0, 0.0, 0.0)
    a: tuple = (0.0, 0.0, 0.0)
    b: tuple = (0.0, 0.0, 0.0)
    point: tuple = (0.0, 0.0, 0.0)
    normal: tuple = (0.0, 1.0, 0.0)
    mesh: str | None = None
    size: float = 1.0
    offset: tuple = (0.0, 0.0, 0.0)
    velocity: tuple = (0.0, 0.0, 0.0)
    start: float = 0.0
    stop: float = math.inf
    friction: float = 0.5


# which keys each shape needs (besides shape/velocity/start/stop/friction)
_NEEDS = {
    "plane": ("point", "normal"),
    "sphere": ("centre", "radius"),
    "box": ("centre", "half_extents"),
    "capsule": ("a", "b", "radius"),
    "mesh": ("mesh",),
}
_OPTIONAL = {"box": ("rotation",), "mesh": ("size", "offset")}
_COMMON = ("shape", "velocity", "start", "stop", "friction")


def _num(r: Reader, v, key, lo=None, lo_open=False):
    """A finite number (``params.number``: no bools, no overflow, no NaN); a ``stop`` may be
    +inf (never stops)."""
    if key.split(".")[-1] == "stop" and isinstance(v, float) and v == math.inf:
        return v
    return r.number(v, key, lo=lo, lo_open=lo_open)


def parse_collisions(data: dict, *, where: str = "scene", base: Path | None = None):
    """``(Collisions | None, [ObstacleSpec])`` from a scene dictionary (the parsed TOML)."""
    r = Reader(where)
    col = None
    eff = data.get("effects", {})
    ct = eff.get("collisions") if isinstance(eff, dict) else None
    if ct is not None:
        sec = "effects.collisions"
        r.take(ct, {"bodies", "self", "radius", "stiffness", "friction"}, sec)
        col = Collisions()
        if "bodies" in ct:
            col.bodies = r.boolean(ct["bodies"], f"{sec}.bodies")
        if "self" in ct:
            col.self_contacts = r.boolean(ct["self"], f"{sec}.self")
        if "radius" in ct:
            col.radius = _num(r, ct["radius"], f"{sec}.radius", lo=0)
        if "stiffness" in ct:
            col.stiffness = _num(r, ct["stiffness"], f"{sec}.stiffness", lo=0)
        if "friction" in ct:
            col.friction = _num(r, ct["friction"], f"{sec}.friction", lo=0)
    obs = data.get("obstacles", [])
    if not isinstance(obs, list):
        r.fail("obstacles", "must be an array of tables ([[obstacles]])")
    specs = []
    for i, t in enumerate(obs):
        sec = f"obstacles[{i}]"
        if not isinstance(t, dict):
            r.fail(sec, "must be a table")
        shape = t.get("shape")
        if shape not in _NEEDS:
            r.fail(f"{sec}.shape", f"must be one of {', '.join(_NEEDS)} (got {shape!r})")
        r.take(t, set(_COMMON) | set(_NEEDS[shape]) | set(_OPTIONAL.get(shape, ())), sec)
        for k in _NEEDS[shape]:
            if k not in t:
                r.fail(f"{sec}.{k}", f"missing (a {shape} needs {', '.join(_NEEDS[shape])})")
        o = ObstacleSpec(shape=shape, friction=col.friction if col is not None else 0.5)
        for k in ("centre", "half_extents", "a", "b", "point", "normal", "offset", "velocity"):
            if k in t:
                setattr(o, k, r.vector(t[k], f"{sec}.{k}"))
        if "rotation" in t:
            o.rotation = r.vector(t["rotation"], f"{sec}.rotation", 4)
            if not any(o.rotation):
                r.fail(f"{sec}.rotation", "must be a non-zero quaternion [w, x, y, z]")
        if "radius" in t:
            o.radius = _num(r, t["radius"], f"{sec}.radius", lo=0, lo_open=True)
        if "size" in t:
            o.size = _num(r, t["size"], f"{sec}.size", lo=0, lo_open=True)
        if "friction" in t:
            o.friction = _num(r, t["friction"], f"{sec}.friction", lo=0)
        if "start" in t:
            o.start = _num(r, t["start"], f"{sec}.start", lo=0)
        if "stop" in t:
            o.stop = _num(r, t["stop"], f"{sec}.stop")
            if o.stop <= o.start:
                r.fail(f"{sec}.stop", f"must be after start ({o.start:g} s)")
        if shape == "box" and min(o.half_extents) <= 0:
            r.fail(f"{sec}.half_extents", "must be 3 positive numbers")
        if shape == "plane" and not any(o.normal):
            r.fail(f"{sec}.normal", "must be a non-zero vector")
        if shape == "mesh":
            name = t["mesh"]
            if not isinstance(name, str):
                r.fail(f"{sec}.mesh", f"must be a string (got {name!r})")
            if base is not None and (base / name).is_file():
                name = str(base / name)
            o.mesh = name
        specs.append(o)
    return col, specs


MESH_CELLS = 96  # signed distance grid nodes along a mesh obstacle's longest side


def build_obstacles(specs):
    """The compiled :class:`physics.obstacles.ObstacleSet` of ``specs`` (None for none); a mesh
    obstacle is loaded and its signed distance grid computed here, once."""
    from softbody_server.physics import obstacles as ob

    if not specs:
        return None
    kinds, rows, data, thick, meshes = [], [], [], [], {}
    n_data = 0
    for i, o in enumerate(specs):
        row = np.zeros(ob.R_COUNT)
        kind = ob.SHAPES[o.shape]
        row[ob.R_VEL : ob.R_VEL + 3] = o.velocity
        row[ob.R_START], row[ob.R_STOP], row[ob.R_MU] = o.start, min(o.stop, 1e300), o.friction
        if o.shape == "plane":
            n = np.asarray(o.normal, float)
            row[ob.R_C : ob.R_C + 3] = o.point
            row[ob.R_U : ob.R_U + 3] = n / np.linalg.norm(n)
        elif o.shape == "sphere":
            row[ob.R_C : ob.R_C + 3] = o.centre
            row[ob.R_RAD] = o.radius
            thick.append(o.radius)
        elif o.shape == "capsule":
            row[ob.R_C : ob.R_C + 3] = o.a
            row[ob.R_U : ob.R_U + 3] = o.b
            row[ob.R_RAD] = o.radius
            thick.append(o.radius)
        elif o.shape == "box":
            row[ob.R_C : ob.R_C + 3] = o.centre
            row[ob.R_U : ob.R_U + 3] = o.half_extents
            row[ob.R_ROT : ob.R_ROT + 9] = ob.quaternion_matrix(o.rotation).reshape(-1)
            thick.append(min(o.half_extents))
        else:
            from softbody_server.assets import resolve_mesh
            from softbody_server.geometry.mesh import load_mesh

            try:
                mesh = load_mesh(resolve_mesh(o.mesh))
            except UserError as exc:
                raise UserError(f"obstacle mesh {o.mesh}: {exc}") from None
            verts = mesh.vertices * o.size + np.asarray(o.offset)
            meshes[i] = (verts, np.asarray(mesh.faces))  # what the viewers draw
            ext = float((verts.max(0) - verts.min(0)).max())
            origin, hg, values = ob.mesh_distance_grid(verts, mesh.faces, ext / MESH_CELLS)
            row[ob.R_C : ob.R_C + 3] = origin
            row[ob.R_U : ob.R_U + 3] = values.shape
            row[ob.R_RAD] = hg
            row[ob.R_MESH0] = n_data
            data.append(values.reshape(-1))
            n_data += values.size
            # the thinnest part a particle must not skip: the deepest inside node, else a cell
            thick.append(max(float(-values.min()), hg))
        kinds.append(kind)
        rows.append(row)
    flat = np.concatenate(data) if data else np.zeros(1)
    return ob.ObstacleSet(np.array(kinds), np.array(rows), flat,
                          min(thick) if thick else math.inf, specs, meshes)  # fmt: skip
