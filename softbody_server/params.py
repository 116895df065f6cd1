"""Every parameter, declared once: name, type, unit, default, range, live-editable, help.

The schema drives the scene parser (:mod:`softbody_server.scene`), the live changes
(``Simulator.set_params`` and its :class:`Params`), the viewers' slider ranges
(:func:`gui_slider`), the native protocol's parameter list (:func:`live_values`) and the README
table (:func:`markdown_table`). Adding a live parameter is one :class:`Param` entry in
:data:`SCHEMA` (plus the physics that reads it).

One validator for numbers, :func:`number` (scene values, live changes and protocol fields):
bools, non-numbers, integers too large for a float, NaN/Inf and values outside the range give
one line naming the value's key (:class:`~softbody_server.errors.UserError`).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass
from typing import Any

from softbody_server.errors import UserError
from softbody_server.physics.solvers import REGISTRY as _SOLVERS

#: the integrators, from the solver registry (one line there adds one)
INTEGRATORS = tuple(_SOLVERS)
IMPLICIT = tuple(n for n, (_, stable) in _SOLVERS.items() if stable)  # one step per frame
#: what a scene or a viewer may ask for: an integrator, or "auto" (physics/solvers/auto.py)
INTEGRATOR_CHOICES = (*INTEGRATORS, "auto")
NEIGHBOURHOODS = (6, 18, 26)
PRECISIONS = ("float32", "float64")
VOXELIZERS = ("raster", "raycast")
EMBEDDINGS = ("trilinear", "corner")

MAX_DT = 0.01  # [s] the stability guard: a frame step is never longer
MIN_DT = 1e-6  # [s]
MAX_SUBSTEPS = 10000
MAX_RESOLUTION = 1000  # cells along the longest side
MAX_BLOCK_PARTICLES = 1_000_000  # a scene block's nx * ny * nz
MAX_INDEX = 2**31 - 1  # particle indices are int32 in the model
MAX_COORDINATE = 1.0e4  # [m] positions, offsets, selector boxes, floor height
MAX_DURATION = 3600.0  # [s] `softbody run` / a scene's duration
MAX_RUN_FRAMES = 1_000_000  # frames one `softbody run` may take (duration / dt)


# ------------------------------------------------------------------------------ validators
def number(value: Any, label: str, *, lo=None, hi=None, lo_open=False, hi_open=False) -> float:
    """``value`` as a finite float in the range, or :class:`UserError` ``"label: problem"``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise UserError(f"{label}: must be a number (got {value!r:.40})")
    try:
        x = float(value)
    except OverflowError:
        raise UserError(f"{label}: {_short(value)} is too large") from None
    if not math.isfinite(x):
        raise UserError(f"{label}: must be finite (got {value!r})")
    if lo is not None and (x < lo or (lo_open and x <= lo)):
        raise UserError(f"{label}: must be {'>' if lo_open else '>='} {lo:g} (got {x:g})")
    if hi is not None and (x > hi or (hi_open and x >= hi)):
        raise UserError(f"{label}: must be {'<' if hi_open else '<='} {hi:g} (got {x:g})")
    return x


def integer(value: Any, label: str, *, lo=None, hi=None) -> int:
    """``value`` as an int in ``[lo, hi]`` (no bools, no floats), or :class:`UserError`."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise UserError(f"{label}: must be an integer (got {value!r:.40})")
    v = int(value)
    if lo is not None and v < lo:
        raise UserError(f"{label}: must be >= {lo} (got {_short(v)})")
    if hi is not None and v > hi:
        raise UserError(f"{label}: must be <= {hi} (got {_short(v)})")
    return v


def vector(value: Any, label: str, n: int = 3, *, lo=None, hi=None) -> tuple[float, ...]:
    """``n`` finite numbers (a list, tuple or array), each in ``[lo, hi]``."""
    try:
        items = list(value.tolist() if hasattr(value, "tolist") else value)
    except TypeError:
        items = None
    if items is None or isinstance(value, str | bytes | dict) or len(items) != n:
        raise UserError(f"{label}: must be {n} numbers (got {value!r:.60})")
    return tuple(number(x, label, lo=lo, hi=hi) for x in items)


def vector3(value: Any, label: str, *, lo=None, hi=None) -> tuple[float, float, float]:
    """Three finite numbers, each in ``[lo, hi]`` (:func:`vector`)."""
    return vector(value, label, 3, lo=lo, hi=hi)  # type: ignore[return-value]


def boolean(value: Any, label: str) -> bool:
    """``true`` or ``false`` (no numbers, no strings)."""
    if not isinstance(value, bool):
        raise UserError(f"{label}: must be true or false (got {value!r:.40})")
    return value


def choice(value: Any, label: str, choices: tuple) -> Any:
    """One of ``choices`` (strings, or integers: then no bools and no floats)."""
    kind = str if isinstance(choices[0], str) else numbers.Integral
    if isinstance(value, bool) or not isinstance(value, kind) or value not in choices:
        names = [str(c) for c in choices]
        options = f"{', '.join(names[:-1])} or {names[-1]}" if len(names) > 1 else names[0]
        raise UserError(f"{label}: must be {options} (got {value!r:.40})")
    return choices[choices.index(value)]


def _short(v: Any) -> str:
    s = str(v)
    return s if len(s) <= 20 else f"{s[:8]}...({len(s)} digits)"


# ---------------------------------------------------------------------------------- schema
@dataclass(frozen=True)
class Param:
    """One parameter. ``kind``: float, int, vec3, choice, bool, str or substeps (int or "auto").

    ``scene``: its key in a scene file (``section.key``; ``bodies.`` = per body; None = live
    only); ``live``: changeable while running (``Simulator.set_params``); ``gui``: the slider's
    soft range ``(lo, hi, step)`` (None: from the current value, ``"scale"``) — sliders always
    contain the current value, clipped to the hard range ``lo``/``hi``.
    """

    name: str
    kind: str
    default: Any
    unit: str = ""
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple = ()
    live: bool = False
    scene: str | None = None
    help: str = ""
    gui: tuple | None = None

    def check(self, value: Any, label: str | None = None) -> Any:
        """The validated, normalised value (raises :class:`UserError` ``"label: problem"``)."""
        label = label or self.name
        k = self.kind
        if k == "float":
            return number(value, label, lo=self.lo, hi=self.hi, lo_open=self.lo_open,
                          hi_open=self.hi_open)  # fmt: skip
        if k == "int":
            return integer(value, label, lo=self.lo, hi=self.hi)
        if k == "substeps":
            if value == "auto" and isinstance(value, str):
                return "auto"
            if isinstance(value, bool) or not isinstance(value, numbers.Integral):
                raise UserError(f"{label}: must be an integer >= 1 or 'auto' (got {value!r:.40})")
            return integer(value, label, lo=self.lo, hi=self.hi)
        if k == "vec3":
            return vector3(value, label, lo=self.lo, hi=self.hi)
        if k == "choice":
            return choice(value, label, self.choices)
        if k == "bool":
            return boolean(value, label)
        if k == "str":
            if not isinstance(value, str):
                raise UserError(f"{label}: must be a string (got {value!r:.40})")
            return value
        raise AssertionError(k)  # a bug in a declaration

    def describe_range(self) -> str:
        if self.choices:
            return " \\| ".join(str(c) for c in self.choices)
        if self.lo is None and self.hi is None:
            return ""
        lo = "" if self.lo is None else f"{'(' if self.lo_open else '['}{self.lo:g}"
        hi = "" if self.hi is None else f"{self.hi:g}{')' if self.hi_open else ']'}"
        extra = ' or "auto"' if self.kind == "substeps" else ""
        return f"{lo or '(-inf'}, {hi or 'inf)'}{extra}"


_C = MAX_COORDINATE
SCHEMA: dict[str, Param] = {p.name: p for p in (
    # live parameters (Simulator.set_params), in Params order
    Param("stiffness", "float", 500.0, "N/m", 0.0, 1.0e8, lo_open=True, live=True,
          scene="material.stiffness", help="spring constant k"),
    Param("damping", "float", 0.5, "N s/m", 0.0, 1.0e4, live=True, scene="material.damping",
          help="spring damping b along the spring axis"),
    Param("particle_mass", "float", 0.01, "kg", 1.0e-6, 1.0e4, live=True,
          scene="material.particle_mass", help="mass of every particle", gui="mass"),
    Param("gravity", "vec3", (0.0, 0.0, 0.0), "m/s^2", -1000.0, 1000.0, live=True,
          scene="effects.gravity", help="absent or [0, 0, 0]: no gravity term",
          gui=(-20.0, 0.0, 0.1)),
    Param("force_strength", "float", 1.0, "N", 0.0, 1.0e4, live=True,
          help="the viewers' local push/pull per particle"),
    Param("global_strength", "float", 0.15, "N", 0.0, 1.0e4, live=True,
          help="the viewers' global force (G / X / Y, toggle) per particle; the viewers set "
               "it to 1.5 times the particle weight"),
    Param("integrator", "choice", "auto", choices=INTEGRATOR_CHOICES, live=True,
          scene="simulation.integrator", help='time integrator; "auto": explicit while it needs '
          "few substeps, else vbd"),
    Param("dt", "float", 0.01, "s", MIN_DT, MAX_DT, live=True, scene="simulation.dt",
          help="frame step (physics runs at 1/dt Hz)"),
    Param("substeps", "substeps", "auto", "", 1, MAX_SUBSTEPS, live=True,
          scene="simulation.substeps", help='integrator steps per frame; "auto": from the '
          "critical step (explicit), 1 (implicit)"),
    Param("drag", "float", 0.0, "N s/m", 0.0, 1.0e4, live=True, scene="effects.drag",
          help="linear air drag per particle (> 0 enables)"),
    Param("velocity_clamp", "float", 0.0, "m/s", 0.0, 1.0e5, live=True,
          scene="effects.velocity_clamp", help="per-particle speed limit (> 0 enables)"),
    Param("neighbours", "choice", 26, choices=NEIGHBOURHOODS, live=True,
          scene="bodies.neighbours", help="lattice neighbourhood (springs per particle)"),
    Param("volume", "bool", False, live=True,
          help="inversion recovery: each cell resists volume change and inversion "
               "(the scene's [effects.volume] section)"),
    Param("volume_stiffness", "float", 0.0, "Pa", 0.0, 1.0e12, live=True,
          scene="effects.volume.stiffness",
          help="kappa of the volume term; 0 = 2 k / a (k the spring stiffness, a the cell edge)"),
    Param("verlet_friction", "float", 0.01, "", 0.0, 1.0, hi_open=True, live=True,
          scene="simulation.verlet_friction", help="Verlet's velocity fraction lost per step"),
    Param("implicit_tolerance", "float", 1e-3, "", 0.0, 1.0, lo_open=True, live=True,
          scene="simulation.implicit_tolerance", help="relative PCG residual (implicit-euler)"),
    Param("implicit_max_iterations", "int", 200, "", 1, 100000, live=True,
          scene="simulation.implicit_max_iterations", help="PCG iterations per Newton step"),
    # scene-only parameters
    Param("duration", "float", 3.0, "s", 0.0, MAX_DURATION, lo_open=True,
          scene="simulation.duration", help="default length of `softbody run`"),
    Param("precision", "choice", "float32", choices=PRECISIONS, scene="simulation.precision",
          help="dtype of the kernel arrays"),
    Param("spring_damping", "bool", True, scene="effects.spring_damping",
          help="false drops the damping term (b = 0)"),
    Param("global_force", "vec3", (0.0, 0.0, 0.0), "N", -1.0e4, 1.0e4,
          scene="effects.global_force", help="force on every particle"),
    Param("floor_height", "float", 0.0, "m", -_C, _C, scene="effects.floor.height",
          help="the ground plane y = height"),
    Param("floor_friction", "float", 0.5, "", 0.0, 100.0, scene="effects.floor.friction",
          help="Coulomb coefficient mu"),
    Param("floor_restitution", "float", 0.0, "", 0.0, 1.0, scene="effects.floor.restitution",
          help="normal bounce"),
    Param("mesh", "str", "bunny", scene="bodies.mesh",
          help="bundled mesh name or a path (relative to the scene file)"),
    Param("block", "int", 2, "particles", 1, MAX_BLOCK_PARTICLES, scene="bodies.block",
          help=f"a full block [nx, ny, nz] instead of a mesh (nx ny nz <= {MAX_BLOCK_PARTICLES})"),
    Param("grid_size", "float", 0.1, "", 0.0, 1.0, lo_open=True, scene="bodies.grid_size",
          help="lattice cell edge in the normalised unit cube"),
    Param("resolution", "int", 10, "cells", 1, MAX_RESOLUTION, scene="bodies.resolution",
          help="cells along the longest side (instead of grid_size)", gui=(2.0, 48.0, 1.0)),
    Param("voxelizer", "choice", "raster", choices=VOXELIZERS, scene="bodies.voxelizer",
          help="inside test of the voxeliser"),
    Param("embedding", "choice", "trilinear", choices=EMBEDDINGS, scene="bodies.embedding",
          help="how mesh vertices follow the lattice"),
    Param("size", "float", 1.0, "m", 0.0, 1000.0, lo_open=True, scene="bodies.size",
          help="edge of the unit cube the mesh is normalised into (a block: longest side)"),
    Param("offset", "vec3", (0.0, 0.0, 0.0), "m", -_C, _C, scene="bodies.offset",
          help="translation of the body"),
)}  # fmt: skip

LIVE = tuple(name for name, p in SCHEMA.items() if p.live)


def spec(name: str) -> Param:
    try:
        return SCHEMA[name]
    except KeyError:
        raise UserError(f"unknown parameter {name!r}") from None


def check(name: str, value: Any, label: str | None = None) -> Any:
    """Validate one parameter's value (``label`` names it in the message; default: its name)."""
    return spec(name).check(value, label)


def check_live(changes: dict) -> dict:
    """Validate live changes ``{name: value}``; all or nothing (raises on the first bad one)."""
    out = {}
    for name, value in changes.items():
        p = SCHEMA.get(name)
        if p is None or not p.live:
            raise UserError(f"unknown parameter {name!r}")
        out[name] = p.check(value)
    return out


def check_neighbours(neighbours: Any, label: str = "neighbours") -> int:
    """The one neighbourhood check: 6, 18 or 26."""
    return int(SCHEMA["neighbours"].check(neighbours, label))


# ------------------------------------------------------------------------------ live values
def _params_class():
    fields = [
        (p.name, Any, dataclasses.field(default=p.default)) for p in SCHEMA.values() if p.live
    ]

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["gravity"] = [float(g) for g in self.gravity]
        return d

    cls = dataclasses.make_dataclass("Params", fields, namespace={"as_dict": as_dict})
    cls.__module__ = __name__
    cls.__doc__ = "Live parameters (one field per live entry of params.SCHEMA; SI units)."
    return cls


Params = _params_class()


def live_values(params: Any) -> dict:
    """The live parameters as JSON-able values (the native protocol's ``Welcome.params``)."""
    out = {}
    for name in LIVE:
        value = getattr(params, name, None)
        if hasattr(value, "tolist"):
            value = value.tolist()
        if isinstance(value, tuple):
            value = list(value)
        if value is not None:
            out[name] = value
    return out


# ------------------------------------------------------------------------------ GUI ranges
def _scale_step(value: float) -> float:
    return float(10 ** math.floor(math.log10(value / 100.0))) if value > 0 else 0.01


def gui_range(name: str, current: float) -> tuple[float, float, float]:
    """``(min, max, step)`` of a slider for ``name`` that always contains ``current``.

    Soft ranges come from the schema's ``gui`` field; "scale" parameters (stiffness, damping,
    mass, force strength) span 0 (mass: one step) to 10 x the current value.
    """
    p = spec(name)
    x = float(current)
    if isinstance(p.gui, tuple):
        lo, hi, step = (float(v) for v in p.gui)
    else:
        step = _scale_step(x)
        hi = 10.0 * x if x > 0 else 1.0
        lo = step if p.gui == "mass" else 0.0
    lo, hi = min(lo, x), max(hi, x)
    if p.lo is not None and p.kind != "vec3":
        lo = max(lo, float(p.lo))
    if p.hi is not None and p.kind != "vec3":
        hi = min(hi, float(p.hi))
    return lo, hi, step


def gui_slider(name: str, current: float) -> dict:
    """Keyword arguments for a viser ``add_slider``: ``min, max, step, initial_value``."""
    lo, hi, step = gui_range(name, current)
    value = int(current) if spec(name).kind == "int" else float(current)
    return {"min": lo, "max": hi, "step": step, "initial_value": value}


# ------------------------------------------------------------------------------------ docs
def markdown_table() -> str:
    """The parameter table of the README (name, scene key, unit, default, range, live, help)."""
    rows = ["| parameter | scene key | unit | default | range | live | meaning |",
            "|---|---|---|---|---|---|---|"]  # fmt: skip
    for p in SCHEMA.values():
        rows.append(
            f"| `{p.name}` | {f'`{p.scene}`' if p.scene else ''} | {p.unit} | `{p.default!r}` "
            f"| {p.describe_range()} | {'yes' if p.live else ''} | {p.help} |"
        )
    return "\n".join(rows)
