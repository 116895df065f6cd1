"""Runtime snapshots as native protocol messages (the endpoint and the client's local mode)."""

from __future__ import annotations

import numpy as np

from softbody_server import protocol as p
from softbody_server.runtime.frames import Frame, Topology


def topology_message(topology: Topology) -> p.Topology:
    """The protocol's :class:`~protocol.Topology` for a loop :class:`~loop.Topology`."""
    obstacles = {}
    if len(topology.obstacle_owner):
        obstacles = {
            "obstacle_vertices": topology.obstacle_vertices,
            "obstacle_faces": topology.obstacle_faces,
            "obstacle_owner": topology.obstacle_owner,
        }
    return p.Topology(
        version=int(topology.version),
        rest_positions=topology.rest_positions,
        alive=np.asarray(topology.alive, np.uint8),
        cells=topology.cells,
        springs=topology.springs,
        mesh_rest=topology.rest_vertices,
        faces=topology.faces,
        cell_size=float(topology.cell_size),
        **obstacles,
    )


def frame_message(frame: Frame, outputs) -> p.Frame:
    """The protocol's :class:`~protocol.Frame` for a loop :class:`~loop.Frame`, carrying only
    ``outputs`` (protocol names)."""
    mesh = "mesh" in outputs
    return p.Frame(
        seq=int(frame.index),
        time=float(frame.sim_time),
        topology_version=int(frame.topology.version),
        paused=bool(frame.stats.paused),
        step_ms=float(frame.stats.step_ms),
        positions=frame.positions if "positions" in outputs else None,
        particle_stress=frame.particle_stress if "particle_stress" in outputs else None,
        spring_stress=frame.spring_stress if "spring_stress" in outputs else None,
        mesh_vertices=frame.mesh_vertices if mesh else None,
        mesh_normals=frame.mesh_normals if mesh else None,
        obstacle_offsets=frame.obstacle_offsets,
    )
