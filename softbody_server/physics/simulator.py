"""The simulator: the one object viewers, ``softbody run`` and the studies drive.

A thin facade over the pieces (docs/architecture.md): a finalized :class:`Model` (from
:class:`~softbody_server.physics.builder.ModelBuilder`; a scene is turned into builder calls by
:func:`softbody_server.scene.build_simulation`), the :class:`State`, the :class:`Control` (forces),
the :class:`~softbody_server.skin.Skin`, live :class:`Params` (``params.SCHEMA``) and the
integrators. Single-threaded: call it only from the simulation thread. One :meth:`step` advances
one frame interval ``params.dt`` (<= 10 ms) in ``substeps`` integrator steps; a watchdog keeps the
state finite (NaN/Inf, divergence or an exception in the step: restore the last good frame,
pause, record an event with its cause).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from softbody_server import params
from softbody_server.errors import UserError
from softbody_server.params import Params
from softbody_server.physics import assemble, solvers, timestep, watchdog
from softbody_server.physics.control import Control
from softbody_server.physics.kernels.springs import Effects
from softbody_server.physics.model import Model
from softbody_server.physics.outputs import STRAIN_RED, Outputs  # noqa: F401
from softbody_server.physics.solvers import auto
from softbody_server.physics.solvers.base import Solver
from softbody_server.physics.state import State
from softbody_server.physics.timestep import AUTO_SAFETY, lattice_lambda_max  # noqa: F401
from softbody_server.physics.watchdog import DIVERGED_POSITION, StepStats, WatchdogEvent  # noqa

MAX_DT = params.MAX_DT  # [s] the stability guard: a frame step is never longer
MAX_SUBSTEPS = params.MAX_SUBSTEPS


class Simulator(Outputs):
    """Steps a model. ``Simulator(scene)`` builds one from a :class:`~softbody_server.scene.Scene`;
    ``Simulator(model=..., params=...)`` steps a model built with ``ModelBuilder``.

    Attributes: ``model`` (:class:`Model`, replaced by cuts and neighbourhood changes),
    ``state`` (:class:`State`), ``params`` (:class:`Params`), ``control`` (:class:`Control`),
    ``skin`` (:class:`~softbody_server.skin.Skin`), ``paused``, ``time`` [s], ``events``
    (:class:`WatchdogEvent` list), ``topology_version``, ``body`` (the first geometry Body or
    None), ``rest_vertices (V, 3) float32``; outputs in :class:`Outputs`.
    """

    def __init__(self, scene=None, *, model: Model | None = None, params=None, control=None,
                 skin=None, body=None):  # fmt: skip
        if scene is not None:
            from softbody_server.scene import build_simulation

            model, params, control, skin, body = build_simulation(scene)
        if model is None:
            raise UserError("Simulator needs a Scene or a model (see physics.builder)")
        from softbody_server.skin import Skin

        self.scene = scene
        self.params = params if params is not None else Params(neighbours=model.neighbours)
        self.control = control if control is not None else Control(model.particle_count)
        self.skin = skin if skin is not None else Skin([])
        self.body = body
        self._initial = model
        #: integrator name -> its solver (kept across changes: a warm start survives)
        self._solvers: dict[str, Solver] = {}
        self.events: list[WatchdogEvent] = []
        self.topology_version = 0
        self._start(State.at_rest(model.rest_positions, model.dtype))

    @classmethod
    def from_mesh(cls, path_or_name, **body_options) -> Simulator:
        """A simulator of the default scene around one mesh (``body_options`` as ``build_body``)."""
        from softbody_server.scene import default_scene

        return cls(default_scene(mesh=str(path_or_name), **body_options))

    def _start(self, state: State) -> None:
        """(Re)start from ``state`` on the finalized model (in the current neighbourhood)."""
        model = self._initial
        if model.neighbours != self.params.neighbours:
            model = model.with_neighbours(self.params.neighbours)
        self.model = model
        self._initial_state = state
        self.control.reset()
        self.state = state.copy()
        self._spare = State.like(self.state)
        self._good = self.state.copy()
        self.time = 0.0
        self.paused = False
        self._stats_substeps = 1
        self._refresh()
        for term in self._arrays.terms:  # contacts keep per-pair friction anchors: forget them
            getattr(term, "clear_anchors", lambda: None)()
        self._apply_forces()

    def reset(self) -> None:
        """Back to the initial state and topology (undoes cuts; keeps the live parameters)."""
        self._start(self._initial_state)
        self.events = []
        self.topology_version += 1

    # -- parameters -----------------------------------------------------------------------
    def set_params(self, **changes) -> None:
        """Validate (``params.SCHEMA``) and apply live parameter changes (raises
        :class:`UserError`; nothing changes when any value is refused)."""
        p = self.params
        new = params.check_live(changes)
        old_integrator = p.integrator
        for name, value in new.items():
            setattr(p, name, value)
        if "neighbours" in new and new["neighbours"] != self.model.neighbours:
            self.model = self.model.with_neighbours(new["neighbours"])
            self.topology_version += 1
        if p.integrator == "verlet" and old_integrator != "verlet":  # "auto" never picks verlet
            self._sync_verlet(self.state)
        self._refresh()

    def _sync_verlet(self, s: State) -> None:
        h = self.params.dt / max(self._stats_substeps, 1)
        s.x_prev[...] = s.x - h * s.v

    def _effects(self) -> Effects:
        return assemble.effects(self.model, self.params, self.control)

    def _refresh(self) -> None:
        """Recompute the kernel coefficients after a parameter/topology change."""
        self._arrays = assemble.step_arrays(
            self.model, self.params, self.control, getattr(self, "_arrays", None)
        )
        p = self.params
        #: the integrator that runs: ``params.integrator``, or what "auto" chose for this scene
        self.integrator_in_use = auto.choose(p.integrator, p.dt, self.critical_step())
        #: the solver of :attr:`integrator_in_use` (``physics.solvers``), on the current model
        self.solver = solvers.follow(self._solvers, self.integrator_in_use, self.model)

    # -- time step ------------------------------------------------------------------------
    def critical_step(self) -> float:
        """Stability limit [s] of the explicit step (:func:`timestep.critical_step`)."""
        return timestep.critical_step(self.model, self.params)

    def substep_count(self) -> int:
        """Integrator steps per frame (fixed, or from :meth:`critical_step` for "auto")."""
        contact = timestep.contact_substeps(
            self.model, self.params, self._arrays, max_speed=self.max_speed,
            pushing=self.control.local_active, integrator=self.integrator_in_use,
        )  # fmt: skip
        return timestep.substep_count(self.model, self.params, self.integrator_in_use, contact)

    def _apply_forces(self) -> None:
        f = self.control.external_force()
        for s in (self.state, self._spare, self._good):
            s.f_ext[...] = f
        self._arrays.effects = self._effects()

    def step(self, n: int = 1) -> StepStats:
        """Advance ``n`` frames of ``params.dt`` (no-op while paused); never leaves NaN/Inf.
        Any exception in a step is reported like a blow-up (an event, restore, pause)."""
        stats = StepStats(paused=self.paused)
        if self.paused:
            return stats
        t0 = time.perf_counter()
        p, sub = self.params, 0
        try:
            sub = self.substep_count()
            if self.integrator_in_use == "verlet" and sub != self._stats_substeps:
                # keep Verlet's implied velocity when the substep length changes
                h_old = p.dt / max(self._stats_substeps, 1)
                self.state.x_prev[...] = self.state.x - h_old * self.state.v
            self._stats_substeps = sub
            self._frames(int(n), p.dt / sub, sub, stats)
        except Exception as exc:
            self._trip(f"the step failed: {type(exc).__name__}: {str(exc)[:200]}", sub, stats)
        stats.substeps = sub
        stats.wall_ms = 1e3 * (time.perf_counter() - t0)
        stats.real_time_factor = stats.sim_time / max(stats.wall_ms * 1e-3, 1e-12)
        stats.paused = self.paused
        stats.cg_iterations = self.solver.last_iterations
        return stats

    def _frames(self, n: int, h: float, sub: int, stats: StepStats) -> None:
        solver, dt = self.solver, self.params.dt
        obstacles = self._arrays.obstacles
        for _ in range(n):
            if obstacles is not None:
                obstacles.time = self.time  # moving obstacles move in simulated time
            if self.control.update(self.time):
                self._apply_forces()
            stats.steps += sub
            if solver.step(self.state, self._spare, self._arrays, h, sub):
                self.state, self._spare = self._spare, self.state
            cause = watchdog.check(self.state)
            if cause is not None:
                self._trip(cause, sub, stats)
                return
            self.time += dt
            stats.frames += 1
            stats.sim_time += dt
            self._good.copy_from(self.state)
            if self.control.balanced:  # the next frame's table, at these positions
                self._apply_forces()

    def _trip(self, cause: str, substeps: int, stats: StepStats) -> None:
        p = self.params
        ev = WatchdogEvent(time=self.time, cause=cause, integrator=p.integrator, dt=p.dt,
                           substeps=substeps, params=p.as_dict())  # fmt: skip
        self.events.append(ev)
        stats.events.append(ev)
        self.state.copy_from(self._good)
        self.paused = True

    def warm_up(self) -> float:
        """Compile (or load from numba's cache) what this simulator is likely to need next, so
        that the first push, wind or cut does not stall the real-time loop: the step with and
        without a local force, a global force and frozen particles, for the current integrator,
        and every output. Runs on a throwaway simulator sharing the (immutable) model: this one
        is untouched. Returns the time taken [ms]."""
        t0 = time.perf_counter()
        m = self.model
        if m.particle_count:
            probe = Simulator(model=m, params=dataclasses.replace(self.params), skin=self.skin)
            probe.step()
            for act in (lambda: probe.set_local_force([0], (0.0, 0.0, 1e-9)),
                        lambda: probe.set_global_force((1e-9, 0.0, 0.0)),
                        probe.clear_local_force, lambda: probe.set_global_force((0.0, 0.0, 0.0)),
                        lambda: probe.cut([m.particle_count - 1])):  # fmt: skip
                act()
                probe.step()
            probe.solver.warm_up(probe.state, probe._spare, probe._arrays)
            for output in (probe.mesh_vertices, probe.particle_stress, probe.energy,
                           probe.max_speed, probe.visible_faces):  # fmt: skip
                output()
        return 1e3 * (time.perf_counter() - t0)

    def substep(self, h: float | None = None) -> None:
        """One raw integrator step of ``h`` [s] (default: the current substep), without the
        watchdog or the clock; for benchmarks. ``step`` is the safe entry point."""
        if h is None:
            h = self.params.dt / self.substep_count()
        if self.solver.step(self.state, self._spare, self._arrays, float(h), 1):
            self.state, self._spare = self._spare, self.state

    def set_state(self, *, positions=None, velocities=None) -> None:
        """Overwrite positions and/or velocities, each ``(P, 3)`` [m], [m/s] (tests, studies);
        the watchdog's last good state follows."""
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

    def mark_good(self) -> None:
        """Take the current state as the watchdog's last good one (after editing ``state``)."""
        self._good.copy_from(self.state)

    # -- forces from the viewers ----------------------------------------------------------
    def set_local_force(self, indices, force, *, balanced: bool = False) -> None:
        """Force [N] on each listed particle (replaces the previous local force).
        ``balanced``: a viewer's click, which dents without moving the body as a whole: the
        force's rigid-body part is taken out over the body it acts on, at the positions of
        each frame's start (:meth:`~softbody_server.physics.control.Control.balanced_table`)."""
        self.control.set_local(indices, force, balanced_on=self if balanced else None)
        self._apply_forces()

    def clear_local_force(self) -> None:
        self.control.clear_local()
        self._apply_forces()

    def set_volume(self, enabled: bool, stiffness: float = 0.0) -> None:
        """Switch the inversion-recovery volume term on or off (``set_params(volume=...,
        volume_stiffness=...)``); ``stiffness`` kappa [Pa], 0 = chosen from the material."""
        self.set_params(volume=bool(enabled), volume_stiffness=stiffness)

    @property
    def volume_enabled(self) -> bool:
        return bool(self.params.volume)

    def set_global_force(self, force) -> None:
        """Force [N] on every particle."""
        self.control.set_global(force)
        self._refresh()

    # -- topology -------------------------------------------------------------------------
    def cut(self, indices) -> int:
        """Remove particles (stable indices): their springs and cells go; returns the count."""
        idx = self.control.indices(indices, "cut")
        self.model, removed = self.model.without_particles(idx)
        if removed:
            for s in (self.state, self._spare, self._good):
                s.v[:, ~self.model.alive] = 0
            self.topology_version += 1
            self._refresh()
        return removed
