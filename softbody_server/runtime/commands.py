"""The command vocabulary, written once: what a viewer may ask of the simulation.

Each command is a frozen dataclass; :func:`apply` runs one on the simulator (on the simulation
thread, through :meth:`SimulationLoop.send <softbody_server.runtime.loop.SimulationLoop.send>`)
and returns its result. :class:`Reload` is the one the loop handles itself (it swaps the
simulator). :func:`from_message` maps the native protocol's command messages onto these, so the
native endpoint and the client's in-process source speak the same commands as the browser
viewer.

Constructors copy and convert their arrays (a command never aliases a viewer's buffer).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from softbody_server import protocol
from softbody_server.errors import UserError
from softbody_server.runtime.contract import Simulated, params_of


def _indices(value) -> np.ndarray:
    return np.array(value, dtype=np.int64).reshape(-1)


def _vector(value) -> np.ndarray:
    return np.array(value, dtype=np.float64).reshape(-1)


@dataclasses.dataclass(frozen=True)
class SetParams:
    """``simulator.set_params(**changes)`` (validated there; ``UserError`` when refused)."""

    changes: Mapping[str, Any]


@dataclasses.dataclass(frozen=True)
class SetLocalForce:
    """Force ``force (3,)`` [N per particle] on ``indices``, replacing the previous one;
    ``balanced``: a click's push, which dents the body without moving it as a whole
    (``Simulator.set_local_force``)."""

    indices: np.ndarray
    force: np.ndarray
    balanced: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "indices", _indices(self.indices))
        object.__setattr__(self, "force", _vector(self.force))


@dataclasses.dataclass(frozen=True)
class ClearLocalForce:
    pass


GRAB_OMEGA_DT = 0.7
"""The grab spring's stiffness: ``k = m_g (GRAB_OMEGA_DT / dt)^2`` with ``m_g`` the grabbed
particles' mass (70 rad/s on them at 100 Hz). The force is held over each frame (a zero-order
hold: an explicit feedback loop), so ``w dt`` must stay well below 1 on the mass it acts on."""

GRAB_FORCE_LIMIT = 10.0
"""A grab's force on each particle is at most this many times ``force_strength`` (the top of
the strength slider): a cursor dragged far away pulls hard, never without bound."""


@dataclasses.dataclass(frozen=True)
class Grab:
    """A damped spring pulling the particles ``indices`` towards ``target (3,)`` [m], like
    MuJoCo's mouse perturbation: the force ``k (target - c) - b v`` is shared evenly as their
    local force (replacing the previous one); ``c`` is their centre, ``k`` is from
    :data:`GRAB_OMEGA_DT`, ``v`` is the velocity at ``c`` of the body's rigid motion (its
    momentum and angular momentum) and ``b = 2 sqrt(k M)`` with ``M`` the body's mass: the
    body as a whole follows critically damped; its own springs damp its deformation. (Damping
    the grabbed particles' own velocity, sampled once a frame, aliases their fast local
    vibration: tried, it shook them at 9 m/s.) The force is computed from the state when the
    command runs, so a viewer sends one per frame while the drag lasts, and
    :class:`ClearLocalForce` on release. Result: the force on each particle [N]."""

    indices: np.ndarray
    target: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "indices", _indices(self.indices))
        target = _vector(self.target)
        if target.shape != (3,) or not np.isfinite(target).all():
            raise UserError("grab: the target must be a finite point (x, y, z)")
        object.__setattr__(self, "target", target)


def _rigid_velocity_at(x: np.ndarray, v: np.ndarray, point: np.ndarray) -> np.ndarray:
    """The velocity at ``point`` of the rigid motion (translation + rotation) with the same
    momentum and angular momentum as the particles ``x``, ``v`` (equal masses)."""
    x, v = x.astype(np.float64), v.astype(np.float64)
    com, v_com = x.mean(axis=0), v.mean(axis=0)
    r = x - com
    momentum = np.cross(r, v - v_com).sum(axis=0)
    inertia = np.eye(3) * np.einsum("ij,ij->", r, r) - r.T @ r
    try:
        omega = np.linalg.solve(inertia, momentum)
    except np.linalg.LinAlgError:  # one particle or a line of them: no rotation to damp
        omega = np.zeros(3)
    return v_com + np.cross(omega, point - com)


def grab_force(sim: Simulated, indices: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The force per particle [N] of :class:`Grab` on ``sim`` now (see there)."""
    positions, velocities = np.asarray(sim.positions), np.asarray(sim.velocities)
    alive = np.asarray(sim.alive)
    p = sim.params
    m = float(p.particle_mass)
    k = m * len(indices) * (GRAB_OMEGA_DT / float(p.dt)) ** 2
    body_mass = m * max(int(np.count_nonzero(alive)), 1)
    centre = positions[indices].astype(np.float64).mean(axis=0)
    v_rigid = _rigid_velocity_at(positions[alive], velocities[alive], centre)
    per = (k * (target - centre) - 2.0 * np.sqrt(k * body_mass) * v_rigid) / len(indices)
    limit = GRAB_FORCE_LIMIT * float(getattr(p, "force_strength", 1.0))
    norm = float(np.linalg.norm(per))
    return per * (limit / norm) if norm > limit else per


@dataclasses.dataclass(frozen=True)
class SetGlobalForce:
    """Force ``force (3,)`` [N] on every particle (replaces the previous global force)."""

    force: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "force", _vector(self.force))


@dataclasses.dataclass(frozen=True)
class Cut:
    """Remove the particles ``indices`` (their springs and cells go); result: how many went."""

    indices: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "indices", _indices(self.indices))


@dataclasses.dataclass(frozen=True)
class SetPaused:
    paused: bool


@dataclasses.dataclass(frozen=True)
class TogglePause:
    pass


@dataclasses.dataclass(frozen=True)
class StepOnce:
    """Advance exactly one step, also (and mainly) while paused; stays paused."""


@dataclasses.dataclass(frozen=True)
class Reset:
    pass


@dataclasses.dataclass(frozen=True)
class ReadParams:
    """Result: the live parameters (:func:`~softbody_server.runtime.contract.params_of`)."""


@dataclasses.dataclass(frozen=True)
class Refresh:
    """Nothing: ends the at-rest state so a frame is published (a viewer changed its view)."""


@dataclasses.dataclass(frozen=True)
class Reload:
    """Build a new simulator with ``build()`` on a worker thread (the current body keeps
    stepping and streaming meanwhile) and swap it in on the simulation thread; if ``build``
    raises, the current body stays. Result: the new simulator."""

    build: Callable[[], Simulated]


Command = (
    SetParams | SetLocalForce | Grab | ClearLocalForce | SetGlobalForce | Cut | SetPaused
    | TogglePause
    | StepOnce | Reset | ReadParams | Refresh | Reload
)  # fmt: skip


def apply(command: Command, sim: Simulated) -> Any:
    """Run ``command`` on ``sim`` (simulation thread); returns the command's result."""
    match command:
        case SetParams(changes):
            return sim.set_params(**changes)
        case SetLocalForce(indices, force, balanced):
            if balanced:
                return sim.set_local_force(indices, force, balanced=True)
            return sim.set_local_force(indices, force)
        case Grab(indices, target):
            alive = np.asarray(sim.alive)
            if len(indices) == 0 or indices.max() >= len(alive) or indices.min() < 0:
                raise UserError("grab: particle index out of range")
            indices = indices[alive[indices]]
            if len(indices) == 0:
                return sim.clear_local_force()  # the grabbed particles were cut away
            force = grab_force(sim, indices, target)
            sim.set_local_force(indices, force)
            return force
        case ClearLocalForce():
            return sim.clear_local_force()
        case SetGlobalForce(force):
            return sim.set_global_force(force)
        case Cut(indices):
            return sim.cut(indices)
        case SetPaused(paused):
            sim.paused = bool(paused)
        case TogglePause():
            sim.paused = not sim.paused
        case StepOnce():
            was_paused = sim.paused
            sim.paused = False
            try:
                return sim.step()
            finally:
                sim.paused = was_paused or sim.paused  # the watchdog may have paused it
        case Reset():
            return sim.reset()
        case ReadParams():
            return params_of(sim)
        case Refresh():
            return None
        case _:
            raise TypeError(f"not a command the simulator applies: {command!r}")


def local_force(indices, direction, strength: float) -> SetLocalForce | ClearLocalForce:
    """A click's push along ``direction`` (any length) of ``strength`` [N per particle] on
    ``indices``, balanced (it dents the body, it does not move it as a whole); no indices: the
    local force ends. Raises ``UserError`` for a zero or non-finite direction."""
    indices = _indices(indices)
    if len(indices) == 0:
        return ClearLocalForce()
    d = _vector(direction)
    norm = float(np.linalg.norm(d))
    if not (np.isfinite(norm) and norm > 0.0):
        raise UserError("local force: direction is the zero vector")
    return SetLocalForce(indices, d / norm * float(strength), balanced=True)


def from_message(message: protocol.Message) -> Command | None:
    """The command a native protocol message asks for (``None``: not a simulation command,
    e.g. ``Ping`` / ``Subscribe`` / ``Reload``, which the endpoint handles). ``UserError`` for
    a command whose values make no sense (the endpoint answers with a notice)."""
    match message:
        case protocol.LocalForce(indices=indices, direction=direction, strength=strength):
            return local_force(indices, direction, strength)
        case protocol.Grab(indices=indices, target=target):
            return Grab(indices, target)
        case protocol.ClearLocalForce():
            return ClearLocalForce()
        case protocol.GlobalForce(force=force):
            return SetGlobalForce(force)
        case protocol.Cut(indices=indices):
            return Cut(indices)
        case protocol.SetParams(changes=changes):
            return SetParams(dict(changes))
    return None
