"""What the runtime needs from a simulator, written down once (:class:`Simulated`).

The loop, the frames and the commands call only what this protocol names, with no ``getattr``
fallbacks: :class:`~softbody_server.physics.Simulator` implements it, and so does the loop tests'
stand-in. Everything here is called on the simulation thread only.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np


class Part(Protocol):
    """One body's mesh (``skin.SkinPart``): its particle and vertex ranges and its attachment."""

    embedding: Any  # geometry.embedding.Embedding
    particle_start: int
    particle_count: int
    vertex_start: int
    vertex_count: int


class Model(Protocol):
    springs: np.ndarray  # (S, 2) int
    cells: np.ndarray  # (C, 8) int, corner c = dx + 2 dy + 4 dz
    cell_alive: np.ndarray  # (C,) bool
    cell_size: float  # [m]
    rest_positions: np.ndarray  # (P, 3) [m]
    parts: Sequence[Any]  # the bodies' particle ranges (particle_start, particle_count)
    obstacles: Any  # physics.obstacles.ObstacleSet (surface(), offsets(t)) or None


class Skin(Protocol):
    parts: Sequence[Part]  # the bodies with a mesh


class Params(Protocol):
    dt: float  # [s] one frame interval (one loop step)


@runtime_checkable
class Simulated(Protocol):
    """The slice of :class:`~softbody_server.physics.Simulator` the runtime drives."""

    model: Model
    skin: Skin
    params: Params
    paused: bool
    time: float  # [s]
    topology_version: int
    events: Sequence[Any]  # watchdog events (``str()`` is the message)

    @property
    def positions(self) -> np.ndarray: ...  # (P, 3) [m]

    @property
    def velocities(self) -> np.ndarray: ...  # (P, 3) [m/s]

    @property
    def alive(self) -> np.ndarray: ...  # (P,) bool

    @property
    def rest_vertices(self) -> np.ndarray: ...  # (V, 3) [m]

    def step(self) -> Any: ...

    def reset(self) -> None: ...

    def set_params(self, **changes: Any) -> None: ...

    def set_local_force(
        self, indices: np.ndarray, force: np.ndarray, *, balanced: bool = False
    ) -> None: ...

    def clear_local_force(self) -> None: ...

    def set_global_force(self, force: np.ndarray) -> None: ...

    def cut(self, indices: np.ndarray) -> int: ...

    def visible_faces(self) -> np.ndarray: ...  # (F', 3) int

    def particle_stress(self) -> np.ndarray: ...  # (P,)

    def spring_stress(self) -> np.ndarray: ...  # (S,)

    def energy(self) -> dict[str, float]: ...  # [J]

    # what the three above return now, as methods of the same names that any thread may call
    # later (``energy=False``: the stresses only)
    def output_snapshot(self, energy: bool = True) -> Any: ...


def params_of(simulator: Simulated) -> dict:
    """The live parameters as JSON-able values (the schema's rule, :func:`params.live_values`)."""
    from softbody_server.params import live_values

    return live_values(simulator.params)
