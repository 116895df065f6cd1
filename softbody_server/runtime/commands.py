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
    """Force ``force (3,)`` [N per particle] on ``indices``, replacing the previous one."""

    indices: np.ndarray
    force: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "indices", _indices(self.indices))
        object.__setattr__(self, "force", _vector(self.force))


@dataclasses.dataclass(frozen=True)
class ClearLocalForce:
    pass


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
    SetParams | SetLocalForce | ClearLocalForce | SetGlobalForce | Cut | SetPaused | TogglePause
    | StepOnce | Reset | ReadParams | Refresh | Reload
)  # fmt: skip


def apply(command: Command, sim: Simulated) -> Any:
    """Run ``command`` on ``sim`` (simulation thread); returns the command's result."""
    match command:
        case SetParams(changes):
            return sim.set_params(**changes)
        case SetLocalForce(indices, force):
            return sim.set_local_force(indices, force)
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
    """A push along ``direction`` (any length) of ``strength`` [N per particle] on ``indices``;
    no indices: the local force ends. Raises ``UserError`` for a zero or non-finite direction."""
    indices = _indices(indices)
    if len(indices) == 0:
        return ClearLocalForce()
    d = _vector(direction)
    norm = float(np.linalg.norm(d))
    if not (np.isfinite(norm) and norm > 0.0):
        raise UserError("local force: direction is the zero vector")
    return SetLocalForce(indices, d / norm * float(strength))


def from_message(message: protocol.Message) -> Command | None:
    """The command a native protocol message asks for (``None``: not a simulation command,
    e.g. ``Ping`` / ``Subscribe`` / ``Reload``, which the endpoint handles). ``UserError`` for
    a command whose values make no sense (the endpoint answers with a notice)."""
    match message:
        case protocol.LocalForce(indices=indices, direction=direction, strength=strength):
            return local_force(indices, direction, strength)
        case protocol.ClearLocalForce():
            return ClearLocalForce()
        case protocol.GlobalForce(force=force):
            return SetGlobalForce(force)
        case protocol.Cut(indices=indices):
            return Cut(indices)
        case protocol.SetParams(changes=changes):
            return SetParams(dict(changes))
    return None
