"""Runtime snapshots as native protocol messages (the endpoint and the client's local mode)."""

from __future__ import annotations

import numpy as np

from softbody_server import protocol as p
from softbody_server.runtime.frames import Frame, Topology
from softbody_server.runtime.push import global_strength, push_strength, strength_slider


def topology_message(topology: Topology) -> p.Topology:
    """The protocol's :class:`~protocol.Topology` for a loop :class:`~loop.Topology`, with the
    mesh's attachment (the client embeds the mesh from the frames' positions)."""
    att = topology.attachment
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
        embedding=att.mode if att is not None else "",
        mesh_corners=att.corners if att is not None else None,
        mesh_coords=att.coords if att is not None else None,
        mesh_normals_rest=att.normals if att is not None else None,
    )


def frame_message(frame: Frame, outputs) -> p.Frame:
    """The protocol's :class:`~protocol.Frame` for a loop :class:`~loop.Frame`, carrying only
    ``outputs`` (protocol names; ``mesh`` means the positions: the client embeds the mesh)."""
    positions = "positions" in outputs or "mesh" in outputs
    return p.Frame(
        seq=int(frame.index),
        time=float(frame.sim_time),
        topology_version=int(frame.topology.version),
        paused=bool(frame.stats.paused),
        step_ms=float(frame.stats.step_ms),
        positions=frame.positions if positions else None,
        particle_stress=frame.particle_stress if "particle_stress" in outputs else None,
        spring_stress=frame.spring_stress if "spring_stress" in outputs else None,
        obstacle_offsets=frame.obstacle_offsets,
    )


def body_push_strength(topology: Topology | None, params) -> float:
    """The push/pull strength [N per particle] the browser viewer sets from the body
    (:func:`~softbody_server.runtime.push.push_strength` of its particles, mass, stiffness
    and cell size; 0 without a body)."""
    rest = np.asarray(topology.rest_positions, np.float64) if topology is not None else ()
    if not len(rest):
        return 0.0
    return push_strength(
        particle_count=int(topology.particle_count),
        particle_mass=float(params["particle_mass"]),
        gravity=params["gravity"],
        stiffness=float(params["stiffness"]),
        cell_size=float(topology.cell_size),
        size=float(np.ptp(rest, axis=0).max()),
    )


def body_global_strength(params) -> float:
    """The global force [N per particle] the viewers set from the body
    (:func:`~softbody_server.runtime.push.global_strength` of its particle mass)."""
    return global_strength(float(params["particle_mass"]))


def params_message(topology: Topology | None, params) -> p.Params:
    """The protocol's :class:`~protocol.Params` for the loop's live ``params``, with the push
    strength set from the body (:func:`body_push_strength`) and the top of the browser's
    strength slider."""
    strength = body_push_strength(topology, params)
    top = strength_slider(strength)["max"] if strength > 0 else 0.0
    return p.Params(params=dict(params), push_strength=float(strength), push_max=float(top))
