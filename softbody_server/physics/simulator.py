"""The simulator: the one object viewers, ``softbody run`` and the studies drive.

Single-threaded: call it only from the simulation thread. One :meth:`Simulator.step` advances one
frame interval ``params.dt`` (≤ 10 ms) in ``substeps`` integrator steps; a NaN/Inf watchdog keeps
the state finite (restore the last good frame, pause, record an event with its cause).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from softbody_server.collision_scene import build_obstacles
from softbody_server.errors import UserError
from softbody_server.physics import integrators as _integrators
from softbody_server.physics import kernels as kn
from softbody_server.physics.integrators import INTEGRATORS, STEPPERS, StepArrays
from softbody_server.physics.model import Model, directions, springs_from_grid
from softbody_server.physics.state import State, aligned_empty
from softbody_server.physics.volume import build_volume_term

# implicit-euler with contacts: substep <= this x 2 / omega_contact (0.9 lets an offset block
# tip off the one below: tests/test_collisions.py::test_two_blocks_stack_at_rest)
IMPLICIT_CONTACT = 0.5
CFL = 0.5  # a particle moves at most this fraction of the contact length per substep


def aligned_zeros(shape, dtype) -> np.ndarray:
    a = aligned_empty(shape, dtype)
    a.fill(0)
    return a


MAX_DT = 0.01  # [s] the stability guard: a frame step is never longer
MAX_SUBSTEPS = 10000
AUTO_SAFETY = 0.9  # fraction of the estimated critical step used by "auto" substeps
STRAIN_RED = 0.1  # |strain| shown as stress 1 ("very red")
DIVERGED_POSITION = 1e6  # [m] a coordinate beyond this counts as diverged


@dataclass
class Params:
    """Live parameters (change them with :meth:`Simulator.set_params`)."""

    stiffness: float = 500.0  # k [N/m]
    damping: float = 0.5  # b [N s/m]
    particle_mass: float = 0.01  # [kg]
    gravity: tuple = (0.0, -9.81, 0.0)  # [m/s^2]
    force_strength: float = 1.0  # [N] the viewers' local push/pull per particle
    integrator: str = "semi-implicit-euler"
    dt: float = 0.01  # [s] frame step, <= 0.01
    substeps: int | str = "auto"
    drag: float = 0.0  # [N s/m]
    velocity_clamp: float = 0.0  # [m/s], 0 = off
    neighbours: int = 26
    verlet_friction: float = 0.01
    implicit_tolerance: float = 1e-3
    implicit_max_iterations: int = 200

    def as_dict(self) -> dict:
        d = asdict(self)
        d["gravity"] = [float(g) for g in self.gravity]
        return d


@dataclass
class StepStats:
    """What one :meth:`Simulator.step` call did."""

    frames: int = 0
    substeps: int = 0  # integrator steps per frame
    steps: int = 0  # integrator steps in this call
    sim_time: float = 0.0  # [s] simulated time advanced
    wall_ms: float = 0.0
    real_time_factor: float = 0.0  # simulated / wall time
    paused: bool = False
    events: list = field(default_factory=list)  # watchdog events raised in this call
    cg_iterations: int = 0  # implicit: PCG iterations of the last step


@dataclass
class WatchdogEvent:
    time: float  # [s] simulated time of the last good frame
    cause: str
    integrator: str
    dt: float
    substeps: int
    params: dict

    def __str__(self) -> str:
        p = self.params
        return (
            f"t={self.time:.3f}s: {self.cause} ({self.integrator}, dt={self.dt:g}s, "
            f"substeps={self.substeps}, k={p['stiffness']:g}, b={p['damping']:g}, "
            f"m={p['particle_mass']:g}); restored the last good state and paused"
        )


@functools.cache
def lattice_lambda_max(neighbours: int) -> float:
    """Largest eigenvalue of the infinite lattice's stiffness operator per unit ``k``.

    The symbol of ``sum_d k u_d u_d^T (y_p - y_{p+d})`` at wave vector ``theta`` is
    ``S(theta) = sum_d (1 - cos theta.d) u_d u_d^T`` (d over all slot directions); its largest
    eigenvalue over ``theta`` in ``[0, pi]^3`` (sampled on a grid that contains the maximiser
    ``(0, 0, pi)``): 4 (6 neighbours), 12 (18), 52/3 (26).
    """
    d = directions(neighbours).astype(np.float64)
    u = d / np.linalg.norm(d, axis=1)[:, None]
    t = np.linspace(0.0, np.pi, 25)
    theta = np.stack(np.meshgrid(t, t, t, indexing="ij"), axis=-1).reshape(-1, 3)
    phase = 1.0 - np.cos(theta @ d.T)
    sym = np.einsum("nk,ka,kb->nab", phase, u, u)
    return float(np.linalg.eigvalsh(sym)[:, -1].max())


def _finite_number(name, value, *, lo=None, lo_open=False, hi=None) -> float:
    if isinstance(value, bool):
        raise UserError(f"{name}: must be a number (got {value!r})")
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise UserError(f"{name}: must be a number (got {value!r})") from None
    if not math.isfinite(x):
        raise UserError(f"{name}: must be finite (got {value!r})")
    if lo is not None and (x < lo or (lo_open and x <= lo)):
        raise UserError(f"{name}: must be {'>' if lo_open else '>='} {lo:g} (got {x:g})")
    if hi is not None and x > hi:
        raise UserError(f"{name}: must be <= {hi:g} (got {x:g})")
    return x


def _vector3(name, value) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise UserError(f"{name}: must be 3 numbers (got {value!r})") from None
    if v.shape != (3,):
        raise UserError(f"{name}: must be 3 numbers (got {value!r})")
    if not np.isfinite(v).all():
        raise UserError(f"{name}: must be finite (got {value!r})")
    return v


def _select(sel, rest: np.ndarray) -> np.ndarray:
    """Boolean mask of particles a scene selector picks (by rest position [m] or index)."""
    P = rest.shape[0]
    m = np.zeros(P, bool)
    if sel.above is not None:
        m |= rest[:, 1] >= sel.above
    if sel.below is not None:
        m |= rest[:, 1] <= sel.below
    if sel.box is not None:
        lo, hi = np.asarray(sel.box[0]), np.asarray(sel.box[1])
        m |= ((rest >= lo) & (rest <= hi)).all(axis=1)
    if sel.indices is not None:
        idx = np.asarray(sel.indices, np.int64)
        if idx.size and idx.max() >= P:
            raise UserError(f"scene: particle index {idx.max()} out of range (0..{P - 1})")
        m[idx] = True
    return m


class Simulator:
    """Steps the bodies of a :class:`~softbody_server.scene.Scene`.

    Attributes: ``model`` (:class:`Model`), ``state`` (:class:`State`),
    ``params`` (:class:`Params`), ``paused``, ``time`` [s], ``events`` (:class:`WatchdogEvent`
    list), ``topology_version``,
    ``body`` (the first geometry Body or None), ``rest_vertices (V, 3) float32``.
    """

    def __init__(self, scene, *, lattices: list | None = None):
        from softbody_server.scene import Scene

        if not isinstance(scene, Scene):
            raise UserError("Simulator needs a Scene (see softbody_server.scene.load_scene)")
        self.scene = scene
        self._lattices = lattices  # pre-built lattices (tests, benchmarks)
        self.params = Params(
            stiffness=scene.material.stiffness,
            damping=scene.material.damping if scene.effects.spring_damping else 0.0,
            particle_mass=scene.material.particle_mass,
            gravity=tuple(float(g) for g in scene.effects.gravity),
            integrator=scene.integrator,
            dt=scene.dt,
            substeps=scene.substeps,
            drag=scene.effects.drag,
            velocity_clamp=scene.effects.velocity_clamp,
            neighbours=max(b.neighbours for b in scene.bodies),
            verlet_friction=scene.verlet_friction,
            implicit_tolerance=scene.implicit_tolerance,
            implicit_max_iterations=scene.implicit_max_iterations,
        )
        self.events: list[WatchdogEvent] = []
        self.topology_version = 0
        self._global_force = np.asarray(scene.effects.global_force, np.float64)
        vol = getattr(scene.effects, "volume", None)
        self._volume_stiffness = None if vol is None else float(vol.stiffness)
        self._collisions = getattr(scene.effects, "collisions", None)
        self._obstacles = build_obstacles(getattr(scene, "obstacles", ()))  # once: mesh grids
        self._build()

    # -- construction ---------------------------------------------------------------------

    @classmethod
    def from_mesh(cls, path_or_name, **body_options) -> Simulator:
        """A simulator of the default scene around one mesh (``body_options`` as ``build_body``)."""
        from softbody_server.scene import default_scene

        return cls(default_scene(mesh=str(path_or_name), **body_options))

    def _build_lattices(self):
        scene = self.scene
        lattices, offsets, names, bodies = [], [], [], []
        for i, spec in enumerate(scene.bodies):
            if self._lattices is not None:
                lat, body = self._lattices[i], None
            elif spec.block is not None:
                from softbody_server.physics.blocks import block_lattice

                spacing = spec.size / max(max(spec.block) - 1, 1)
                lat = block_lattice(spec.block, spacing=spacing, neighbours=spec.neighbours)
                body = None
            else:
                from softbody_server.geometry.body import build_body

                body = build_body(
                    spec.mesh,
                    grid_size=spec.grid_size,
                    resolution=spec.resolution,
                    voxelizer=spec.voxelizer,
                    neighbours=spec.neighbours,
                    embedding=spec.embedding,
                )
                lat = body.lattice
                if spec.size != 1.0:
                    lat = SimpleNamespace(
                        particle_pos=lat.particle_pos * spec.size,
                        particle_grid=lat.particle_grid,
                        cells=lat.cells,
                        springs=lat.springs,
                        rest_length=lat.rest_length * spec.size,
                        stiffness_scale=getattr(lat, "stiffness_scale", None),
                        neighbours=lat.neighbours,
                        cell_size=lat.cell_size * spec.size,
                    )
            lattices.append(lat)
            offsets.append(np.asarray(spec.offset, float))
            names.append(Path(spec.mesh).stem if spec.mesh else f"block{i}")
            bodies.append(body)
        return lattices, offsets, names, bodies

    def _build(self) -> None:
        scene = self.scene
        lattices, offsets, names, bodies = self._build_lattices()
        model = Model.from_lattices(lattices, offsets=offsets, names=names, dtype=scene.precision)
        if model.neighbours != self.params.neighbours:
            self._rebuild_springs(model, self.params.neighbours)
        model.cell_size = float(getattr(lattices[0], "cell_size", 0.0) or 0.0)
        # meshes attached to the lattice
        v0 = 0
        rest_vertices = []
        for part, body, spec, off in zip(model.parts, bodies, scene.bodies, offsets, strict=True):
            part.source = body
            if body is None or getattr(body, "attachment", None) is None:
                continue
            verts = np.asarray(body.mesh.vertices, np.float64) * spec.size + off
            part.embedding = body.attachment
            part.vertex_start = v0
            part.vertex_count = verts.shape[0]
            part.faces = np.asarray(body.mesh.faces, np.int32) + v0
            part.rest_vertices = verts
            rest_vertices.append(verts)
            v0 += verts.shape[0]
        self.model = model
        self.body = bodies[0]
        self.rest_vertices = (
            np.concatenate(rest_vertices).astype(np.float32)
            if rest_vertices
            else np.zeros((0, 3), np.float32)
        )
        self._vertex_count = v0
        rest = model.rest_positions
        for sel in scene.effects.pins:
            model.pinned |= _select(sel, rest)
        model.refresh_frozen()
        self._scripted = [(f, _select(f.where, rest)) for f in scene.effects.forces]
        self._scripted_on: tuple = ()
        self._local_idx = np.zeros(0, np.int64)
        self._local_force = np.zeros(3)
        self.state = State.at_rest(rest, model.dtype)
        self._spare = State.like(self.state)
        self._good = self.state.copy()
        self.time = 0.0
        self.paused = False
        self._stats_substeps = 1
        self._refresh()
        self._apply_forces()

    # -- parameters -----------------------------------------------------------------------

    def set_params(self, **changes) -> None:
        """Validate and apply live parameter changes (raises :class:`UserError`)."""
        p = self.params
        new = {}
        for name, value in changes.items():
            if name == "stiffness":
                new[name] = _finite_number("stiffness", value, lo=0, lo_open=True)
            elif name in ("damping", "drag", "velocity_clamp", "force_strength"):
                new[name] = _finite_number(name, value, lo=0)
            elif name == "particle_mass":
                new[name] = _finite_number(name, value, lo=0, lo_open=True)
            elif name == "gravity":
                new[name] = tuple(float(g) for g in _vector3("gravity", value))
            elif name == "dt":
                new[name] = _finite_number("dt", value, lo=0, lo_open=True, hi=MAX_DT)
            elif name == "integrator":
                if value not in INTEGRATORS:
                    raise UserError(
                        f"integrator: unknown {value!r} (choose from {', '.join(INTEGRATORS)})"
                    )
                new[name] = value
            elif name == "substeps":
                if value == "auto":
                    new[name] = "auto"
                else:
                    if isinstance(value, bool) or not isinstance(value, int | np.integer):
                        raise UserError(
                            f"substeps: must be an integer >= 1 or 'auto' (got {value!r})"
                        )
                    if not 1 <= int(value) <= MAX_SUBSTEPS:
                        raise UserError(f"substeps: must be in 1..{MAX_SUBSTEPS} (got {value})")
                    new[name] = int(value)
            elif name == "neighbours":
                if value not in (6, 18, 26):
                    raise UserError(f"neighbours: must be 6, 18 or 26 (got {value!r})")
                new[name] = int(value)
            elif name == "verlet_friction":
                f = _finite_number(name, value, lo=0)
                if f >= 1:
                    raise UserError(f"verlet_friction: must be in [0, 1) (got {f:g})")
                new[name] = f
            elif name == "implicit_tolerance":
                new[name] = _finite_number(name, value, lo=0, lo_open=True)
            elif name == "implicit_max_iterations":
                new[name] = int(_finite_number(name, value, lo=1))
            else:
                raise UserError(f"unknown parameter {name!r}")
        old_integrator = p.integrator
        for name, value in new.items():
            setattr(p, name, value)
        if "neighbours" in new and new["neighbours"] != self.model.neighbours:
            self._rebuild_springs(self.model, new["neighbours"])
            self.topology_version += 1
        if p.integrator == "verlet" and old_integrator != "verlet":
            self._sync_verlet(self.state)
        self._refresh()

    def _rebuild_springs(self, model: Model, neighbours: int) -> None:
        """New neighbourhood: springs from the rest lattice of each body; state untouched."""
        springs, rest = [], []
        for part in model.parts:
            sl = slice(part.particle_start, part.particle_start + part.particle_count)
            s, r = springs_from_grid(
                model.particle_grid[sl], model.rest_positions[sl], neighbours, model.alive[sl]
            )
            springs.append(s + part.particle_start)
            rest.append(r)
        model.set_springs(np.concatenate(springs), np.concatenate(rest), neighbours=neighbours)

    def _sync_verlet(self, s: State) -> None:
        h = self.params.dt / max(self._stats_substeps, 1)
        s.x_prev[...] = s.x - h * s.v

    def _effects(self) -> kn.Effects:
        p = self.params
        m = self.model
        return kn.Effects(
            damping=p.damping > 0,
            gravity=any(g != 0 for g in p.gravity),
            global_force=bool(np.any(self._global_force != 0)),
            local_force=bool(
                self._local_idx.size
                or self._scripted_on
                or self._volume_stiffness is not None
                or self._collisions is not None
            ),
            floor=self.scene.effects.floor is not None,
            frozen=bool(m.frozen.any()),
            drag=p.drag > 0,
            clamp=p.velocity_clamp > 0,
            table=not m.uniform,
        )

    def _refresh(self) -> None:
        """Recompute the kernel coefficients after a parameter/topology change."""
        p = self.params
        m = self.model
        c = np.zeros(kn.C_COUNT, m.dtype)
        c[kn.C_K] = p.stiffness
        c[kn.C_B] = p.damping
        c[kn.C_INV_M] = 1.0 / p.particle_mass
        c[kn.C_GX : kn.C_GZ + 1] = p.gravity
        c[kn.C_FX : kn.C_FZ + 1] = self._global_force
        fl = self.scene.effects.floor
        if fl is not None:
            c[kn.C_FLOOR_Y] = fl.height
            c[kn.C_FLOOR_MU] = fl.friction
            c[kn.C_FLOOR_E] = fl.restitution
        c[kn.C_DRAG] = p.drag
        c[kn.C_VMAX] = p.velocity_clamp
        c[kn.C_VERLET_F] = p.verlet_friction
        P = m.particle_count
        nblk = (P + kn.BLOCK - 1) // kn.BLOCK
        old = getattr(self, "_arrays", None)
        scratch = (
            old.scratch
            if old is not None and old.scratch.shape[0] == nblk and old.scratch.dtype == m.dtype
            else aligned_zeros((nblk, 3, kn.BLOCK), m.dtype)
        )
        self._arrays = StepArrays(
            model=m,
            effects=self._effects(),
            c=c,
            scratch=scratch,
            parallel=P >= _integrators.SERIAL_BELOW,
            floor=(fl.height, fl.friction, fl.restitution) if fl is not None else None,
            vmax=p.velocity_clamp,
            implicit_rtol=p.implicit_tolerance,
            implicit_max_iterations=p.implicit_max_iterations,
            work=old.work if old is not None else {},
            terms=self._terms(old),
            obstacles=self._obstacles,
        )

    def _terms(self, old) -> tuple:
        """The force terms of the scene's effects, in order: volume, contacts."""
        p = self.params
        m = self.model
        terms = []
        if self._volume_stiffness is not None:
            terms.append(build_volume_term(m, self._volume_stiffness, p.stiffness))
        col = self._collisions
        if col is not None:
            from softbody_server.physics.collide import (
                ContactTerm,
                default_radius,
                surface_particles,
            )

            coef = dict(
                radius=col.radius or default_radius(m),
                stiffness=col.stiffness or p.stiffness,
                damping=p.damping,
                friction=col.friction,
                mass=p.particle_mass,
                bodies=col.bodies,
                self_contacts=col.self_contacts,
            )
            prev = next((t for t in (old.terms if old else ()) if t.kind == "contacts"), None)
            if prev is not None and prev.model is m and prev.total.shape[1] == m.particle_count:
                prev.set_coefficients(**coef)  # keep the preallocated arrays
                prev.surface = surface_particles(m)  # cuts expose new surface
                terms.append(prev)
            else:
                terms.append(ContactTerm(m, **coef))
        return tuple(terms)

    # -- time step ------------------------------------------------------------------------

    def critical_step(self) -> float:
        """Stability limit [s] of the explicit step, from the stiffest lattice mode.

        A lattice's stiffness matrix is a sum of spring terms ``k u u^T``; a finite (carved) lattice
        has a subset of the infinite lattice's terms, so its largest eigenvalue is at most the
        infinite lattice's ``lambda k_max`` (:func:`lattice_lambda_max`: 4, 12, 52/3 for 6/18/26
        neighbours; a chain gives the familiar omega^2 = 4 k / m). Damping shares the mode:
        ``gamma = lambda b / m``. Semi-implicit Euler on ``x'' = -omega^2 x - gamma x'`` is stable
        for ``h^2 omega^2 + 2 h gamma < 4``, i.e. ``h < 4 / (gamma + sqrt(gamma^2 + 4 omega^2))``.
        """
        m = self.model
        if m.spring_count == 0:
            return math.inf
        p = self.params
        lam = lattice_lambda_max(m.neighbours)
        k_max = p.stiffness * (float(m.stiffness_scale.max()) if m.spring_count else 1.0)
        terms = self._arrays.terms
        extra_k = sum(t.eigen_bound for t in terms)
        extra_b = sum(getattr(t, "damping_bound", 0.0) for t in terms)
        omega2 = (lam * k_max + extra_k) / p.particle_mass
        gamma = (lam * p.damping + extra_b) / p.particle_mass
        return 4.0 / (gamma + math.sqrt(gamma * gamma + 4.0 * omega2))

    def substep_count(self) -> int:
        """Integrator steps per frame (fixed, or from :meth:`critical_step` for "auto")."""
        p = self.params
        contact = self._contact_substeps()  # 1 without contacts and obstacles
        if p.substeps != "auto":
            return max(int(p.substeps), contact)
        if p.integrator == "implicit-euler":
            return contact
        crit = AUTO_SAFETY * self.critical_step()
        return int(min(MAX_SUBSTEPS, max(contact, math.ceil(p.dt / crit - 1e-9))))

    def contact_length(self) -> float:
        """[m] the shortest distance a particle must not cross in one substep: the contact
        distance and half the thinnest obstacle's thickness (inf without either)."""
        a = self._arrays
        lengths = [t.distance for t in a.terms if t.kind == "contacts"]
        if a.obstacles is not None:
            lengths.append(a.obstacles.thickness)
        return min(lengths) if lengths else math.inf

    def _contact_substeps(self) -> int:
        """Substeps a frame needs so that no particle crosses a contact (CFL-like): the speed
        bound is the current largest speed plus what gravity and the push strength add over a
        frame, plus the obstacles' speed; a substep moves at most ``CFL`` of the contact length.
        Implicit-euler treats contacts explicitly, so it also keeps the contact term's explicit
        stability limit. 1 without contacts or obstacles."""
        L = self.contact_length()
        if not math.isfinite(L):
            return 1
        p = self.params
        a = self._arrays
        g = float(np.linalg.norm(p.gravity))
        push = p.force_strength / p.particle_mass if self._local_idx.size else 0.0
        vobs = a.obstacles.max_speed() if a.obstacles is not None else 0.0
        vmax = self.max_speed() + p.dt * (g + push) + vobs
        if p.velocity_clamp > 0:
            vmax = min(vmax, p.velocity_clamp + vobs)
        n = math.ceil(vmax * p.dt / (CFL * L) - 1e-9)
        if p.integrator == "implicit-euler":
            k = sum(t.eigen_bound for t in a.terms if t.kind == "contacts")
            if k > 0:
                omega = math.sqrt(k / p.particle_mass)
                n = max(n, math.ceil(p.dt * omega / (2 * IMPLICIT_CONTACT)))
        return int(min(MAX_SUBSTEPS, max(1, n)))

    def _update_scripted(self) -> None:
        on = tuple(i for i, (f, _) in enumerate(self._scripted) if f.start <= self.time < f.stop)
        if on != self._scripted_on:
            self._scripted_on = on
            self._apply_forces()

    def _apply_forces(self) -> None:
        f = np.zeros((3, self.model.particle_count))
        if self._local_idx.size:
            f[:, self._local_idx] += self._local_force[:, None]
        for i in self._scripted_on:
            sf, mask = self._scripted[i]
            f[:, mask] += np.asarray(sf.force)[:, None]
        for s in (self.state, self._spare, self._good):
            s.f_ext[...] = f
        self._arrays.effects = self._effects()

    def step(self, n: int = 1) -> StepStats:
        """Advance ``n`` frames of ``params.dt`` (no-op while paused); never leaves NaN/Inf."""
        stats = StepStats(paused=self.paused)
        if self.paused:
            return stats
        t0 = time.perf_counter()
        p = self.params
        sub = self.substep_count()
        if p.integrator == "verlet" and sub != self._stats_substeps:
            # keep Verlet's implied velocity when the substep length changes
            h_old = p.dt / max(self._stats_substeps, 1)
            self.state.x_prev[...] = self.state.x - h_old * self.state.v
        self._stats_substeps = sub
        h = p.dt / sub
        stepper = STEPPERS[p.integrator]
        a = self._arrays
        for _ in range(int(n)):
            if a.obstacles is not None:
                a.obstacles.time = self.time
            self._update_scripted()
            if stepper(a, self.state, self._spare, h, sub):
                self.state, self._spare = self._spare, self.state
            stats.steps += sub
            cause = self._check()
            if cause is not None:
                ev = WatchdogEvent(
                    time=self.time,
                    cause=cause,
                    integrator=p.integrator,
                    dt=p.dt,
                    substeps=sub,
                    params=p.as_dict(),
                )
                self.events.append(ev)
                stats.events.append(ev)
                self.state.copy_from(self._good)
                self.paused = True
                break
            self.time += p.dt
            stats.frames += 1
            stats.sim_time += p.dt
            self._good.copy_from(self.state)
        stats.substeps = sub
        stats.wall_ms = 1e3 * (time.perf_counter() - t0)
        stats.real_time_factor = stats.sim_time / max(stats.wall_ms * 1e-3, 1e-12)
        stats.paused = self.paused
        stats.cg_iterations = a.last_iterations
        return stats

    def warm_up(self) -> float:
        """Compile (or load from numba's cache) the kernel variants this simulator is likely to
        need next: the current effects with and without a local force and with and without
        frozen particles (a cut), for the current integrator. Runs zero substeps, so the state is
        untouched. Returns the time taken [ms]. Call it at start-up so that the first push or
        cut does not stall the real-time loop on a compilation."""
        t0 = time.perf_counter()
        a = self._arrays
        base = a.effects
        scheme = {"semi-implicit-euler": "euler", "verlet": "verlet"}.get(self.params.integrator)
        m = self.model
        s, o = self.state, self._spare
        for lf in (False, True):
            for fr in (base.frozen, True):
                eff = base._replace(local_force=lf, frozen=fr)
                if scheme is not None:
                    ker = kn.explicit_step_kernel(scheme, eff, m.dtype.name, a.parallel)
                    ker(s.x, s.v, s.x_prev, *m.topology, m.frozen, s.f_ext, a.c, a.scratch,
                        o.x, o.v, o.x_prev, 0)  # fmt: skip
                else:
                    kn.acceleration_kernel(eff, m.dtype.name, a.parallel)
        for term in a.terms:  # forces into the term's own buffer: the state is untouched
            term.with_external(s.x, s.v, s.f_ext, a.parallel)
        if a.obstacles is not None:  # the projection on a copy
            x, v = s.x.copy(), s.v.copy()
            a.obstacles.project(x, v, x.copy(), m.frozen, 0.0, False)
            a.obstacles.time = self.time
        return 1e3 * (time.perf_counter() - t0)

    def substep(self, h: float | None = None) -> None:
        """One raw integrator step of ``h`` [s] (default: the current substep), without the
        watchdog or the clock; for benchmarks. ``step`` is the safe entry point."""
        if h is None:
            h = self.params.dt / self.substep_count()
        if STEPPERS[self.params.integrator](self._arrays, self.state, self._spare, float(h), 1):
            self.state, self._spare = self._spare, self.state

    def _check(self) -> str | None:
        s = self.state
        code = kn.check_state(s.x, s.v, DIVERGED_POSITION)
        if code == 1:
            return "non-finite position or velocity (NaN/Inf)"
        if code == 2:
            return f"diverged (a coordinate beyond {DIVERGED_POSITION:g} m)"
        return None

    def set_state(self, positions=None, velocities=None) -> None:
        """Overwrite positions and/or velocities, each ``(P, 3)`` [m], [m/s] (tests, studies)."""
        P = self.model.particle_count
        for name, value, dst in (("positions", positions, "x"), ("velocities", velocities, "v")):
            if value is None:
                continue
            arr = np.asarray(value, dtype=np.float64)
            if arr.shape != (P, 3) or not np.isfinite(arr).all():
                raise UserError(f"{name}: must be a finite ({P}, 3) array")
            for s in (self.state, self._good):
                getattr(s, dst)[...] = arr.T
        h = self.params.dt / max(self.substep_count(), 1)
        for s in (self.state, self._good):
            s.x_prev[...] = s.x - h * s.v
        self._stats_substeps = self.substep_count()

    def reset(self) -> None:
        """Back to the scene's rest state (undoes cuts and neighbourhood changes)."""
        self._build()
        self.events = []
        self.topology_version += 1

    # -- forces from the viewers ----------------------------------------------------------

    def _indices(self, indices, what: str) -> np.ndarray:
        try:
            idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        except (TypeError, ValueError):
            raise UserError(f"{what}: particle indices must be integers") from None
        P = self.model.particle_count
        if idx.size and (idx.min() < 0 or idx.max() >= P):
            raise UserError(f"{what}: particle index out of range 0..{P - 1}")
        return idx

    def set_local_force(self, indices, force) -> None:
        """Force [N] on each listed particle (replaces the previous local force)."""
        self._local_idx = np.unique(self._indices(indices, "local force"))
        self._local_force = _vector3("local force", force)
        if not np.any(self._local_force):
            self._local_idx = np.zeros(0, np.int64)
        self._apply_forces()

    def clear_local_force(self) -> None:
        self._local_idx = np.zeros(0, np.int64)
        self._apply_forces()

    def set_volume(self, enabled: bool, stiffness: float = 0.0) -> None:
        """Switch the inversion-recovery volume term on or off live; ``stiffness`` kappa [Pa],
        0 = chosen from the material (see :mod:`softbody_server.physics.volume`)."""
        if enabled:
            self._volume_stiffness = _finite_number("volume stiffness", stiffness, lo=0)
        else:
            self._volume_stiffness = None
        self._refresh()

    @property
    def volume_enabled(self) -> bool:
        return self._volume_stiffness is not None

    def set_global_force(self, force) -> None:
        """Force [N] on every particle."""
        self._global_force = _vector3("global force", force)
        self._refresh()

    # -- topology -------------------------------------------------------------------------

    def cut(self, indices) -> int:
        """Remove particles (stable indices): their springs and cells go; returns the count."""
        idx = self._indices(indices, "cut")
        removed = self.model.remove_particles(idx)
        if removed:
            for s in (self.state, self._spare, self._good):
                s.v[:, ~self.model.alive] = 0
            self.topology_version += 1
            self._refresh()
        return removed

    # -- outputs --------------------------------------------------------------------------

    @property
    def positions(self) -> np.ndarray:
        """``(P, 3)`` [m] view of the current positions (model dtype)."""
        return self.state.positions

    @property
    def velocities(self) -> np.ndarray:
        return self.state.velocities

    @property
    def alive(self) -> np.ndarray:
        return self.model.alive

    def spring_lengths(self) -> np.ndarray:
        out = np.empty(self.model.spring_count, np.float64)
        kn.spring_lengths(self.state.x, self.model.springs, out)
        return out

    def spring_stress(self) -> np.ndarray:
        """``(S,) float32``: |strain| / 0.1 per live spring (0 at rest, 1 = 10 % strain)."""
        m = self.model
        if m.spring_count == 0:
            return np.zeros(0, np.float32)
        strain = np.abs(self.spring_lengths() / m.rest_length - 1.0)
        return (strain / STRAIN_RED).astype(np.float32)

    def particle_stress(self) -> np.ndarray:
        """``(P,) float32``: mean stress of a particle's springs (0 for none)."""
        m = self.model
        ss = self.spring_stress()
        tab = m.slot_spring
        has = tab >= 0
        if ss.size == 0:
            return np.zeros(m.particle_count, np.float32)
        vals = np.where(has, ss[np.maximum(tab, 0)], 0).sum(axis=0)
        cnt = has.sum(axis=0)
        return (vals / np.maximum(cnt, 1)).astype(np.float32)

    def mesh_vertices(self) -> tuple[np.ndarray, np.ndarray]:
        """Deformed mesh ``(vertices (V, 3) float32, normals (V, 3) float32)``."""
        V = self._vertex_count
        verts = np.zeros((V, 3), np.float32)
        normals = np.zeros((V, 3), np.float32)
        if V == 0:
            return verts, normals
        from softbody_server.geometry.embedding import embed

        pos = np.ascontiguousarray(self.state.positions, dtype=np.float64)
        for part in self.model.parts:
            if part.embedding is None:
                continue
            sl = slice(part.particle_start, part.particle_start + part.particle_count)
            vs = slice(part.vertex_start, part.vertex_start + part.vertex_count)
            embed(part.embedding, pos[sl], verts[vs], normals[vs])
        return verts, normals

    def vertex_visible(self) -> np.ndarray:
        """``(V,) bool``: a vertex is shown while its cell is alive."""
        vis = np.ones(self._vertex_count, bool)
        for part in self.model.parts:
            if part.embedding is None:
                continue
            vc = np.asarray(part.embedding.vertex_cell, np.int64) + part.cell_start
            vs = slice(part.vertex_start, part.vertex_start + part.vertex_count)
            vis[vs] = self.model.cell_alive[vc]
        return vis

    def visible_faces(self) -> np.ndarray:
        """``(F', 3) int32`` faces whose three vertices still have a live cell."""
        faces = [part.faces for part in self.model.parts if part.embedding is not None]
        if not faces:
            return np.zeros((0, 3), np.int32)
        f = np.concatenate(faces)
        vis = self.vertex_visible()
        return f[vis[f].all(axis=1)].astype(np.int32)

    def energy(self) -> dict[str, float]:
        """``kinetic``, ``spring``, ``gravity`` (relative to y = 0) and ``total`` [J]."""
        m = self.model
        p = self.params
        alive = m.alive
        v = self.state.v[:, alive].astype(np.float64)
        x = self.state.x[:, alive].astype(np.float64)
        kinetic = 0.5 * p.particle_mass * float((v * v).sum())
        if m.spring_count:
            ext = self.spring_lengths() - m.rest_length
            spring = 0.5 * p.stiffness * float((m.stiffness_scale * ext * ext).sum())
        else:
            spring = 0.0
        g = np.asarray(p.gravity, np.float64)
        movable = ~m.pinned[alive]
        gravity = -p.particle_mass * float((g[:, None] * x[:, movable]).sum())
        terms = {t.kind: t.energy(self.state.x) for t in self._arrays.terms}
        volume = terms.get("volume", 0.0)
        contact = terms.get("contacts", 0.0)
        return {
            "kinetic": kinetic,
            "spring": spring,
            "gravity": gravity,
            "volume": volume,
            "contact": contact,
            "total": kinetic + spring + gravity + volume + contact,
        }

    def obstacle_distance(self) -> np.ndarray:
        """``(P_live,)`` smallest signed distance [m] of each live particle to the obstacles
        (+inf without obstacles)."""
        obs = self._arrays.obstacles
        x = np.asarray(self.state.positions, np.float64)[self.model.alive]
        if obs is None:
            return np.full(x.shape[0], np.inf)
        return obs.signed_distance(x, self.time)

    def max_speed(self) -> float:
        """Largest particle speed [m/s]."""
        if self.model.particle_count == 0:
            return 0.0
        return float(kn.max_speed_kernel(self.state.v))

    def describe(self) -> dict[str, Any]:
        """Particle/spring/cell counts, integrator, dt, substeps (for CLIs and viewers)."""
        return {
            "particles": int(self.model.alive.sum()),
            "springs": self.model.spring_count,
            "cells": int(self.model.cell_alive.sum()),
            "integrator": self.params.integrator,
            "dt": self.params.dt,
            "substeps": self.substep_count(),
            "effects": [k for k, v in self._arrays.effects._asdict().items() if v],
        }
