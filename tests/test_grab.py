"""Grab and drag: a damped spring from the grabbed particles to the point under the cursor.

The command on a real simulator (it pulls the grabbed particles to the target and stays stable
when the target jumps away), then a real viser viewer receiving the drag messages a browser
sends (start / update / end), and a protocol round trip of the native client's message.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from live import positions, viewer_server, wait_for

from softbody_server import protocol
from softbody_server.runtime import commands


def _floating_cube():
    from softbody_server.runtime.builder import default_builder

    sim = default_builder("cube", resolution=4)
    sim.set_params(gravity=(0.0, 0.0, 0.0))
    return sim


def _corner_patch(sim, radius: float = 0.3) -> np.ndarray:
    x = np.asarray(sim.positions, np.float64)
    top = int(np.argmax(x @ [1.0, 1.0, 1.0]))
    return np.flatnonzero(np.linalg.norm(x - x[top], axis=1) <= radius)


def test_grab_pulls_the_grabbed_particles_to_the_target_and_ends_on_release():
    sim = _floating_cube()
    idx = _corner_patch(sim)
    x0 = np.asarray(sim.positions, np.float64)
    target = x0[idx].mean(axis=0) + [0.3, 0.2, 0.0]
    for _ in range(300):  # 3 s of frames, one command per frame as a viewer sends them
        commands.apply(commands.Grab(idx, target), sim)
        sim.step()
    centre = np.asarray(sim.positions, np.float64)[idx].mean(axis=0)
    assert not sim.paused, "the watchdog tripped"
    # A free body: nothing holds it back, so the grabbed centre reaches the target.
    assert np.linalg.norm(centre - target) < 0.01, centre - target
    # ...and stays there (the body may still turn about the held point: nothing resists that).
    assert np.linalg.norm(np.asarray(sim.velocities)[idx].mean(axis=0)) < 0.05
    commands.apply(commands.ClearLocalForce(), sim)
    assert sim.control.local_idx.size == 0


def test_grab_force_is_bounded_and_stable_when_the_cursor_jumps_far_away():
    sim = _floating_cube()
    idx = _corner_patch(sim)
    far = np.asarray(sim.positions, np.float64)[idx].mean(axis=0) + [50.0, 0.0, 0.0]
    forces = []
    for _ in range(50):
        forces.append(commands.apply(commands.Grab(idx, far), sim))
        sim.step()
    limit = commands.GRAB_FORCE_LIMIT * sim.params.force_strength
    assert max(np.linalg.norm(f) for f in forces) <= limit * (1 + 1e-9)
    assert not sim.paused and np.isfinite(np.asarray(sim.positions)).all()


def test_grab_of_cut_particles_or_bad_values_is_refused_or_ends():
    from softbody_server.errors import UserError

    sim = _floating_cube()
    idx = _corner_patch(sim)
    with pytest.raises(UserError, match="target"):
        commands.Grab(idx, (np.nan, 0.0, 0.0))
    with pytest.raises(UserError, match="out of range"):
        commands.apply(commands.Grab([10**6], (0.0, 0.0, 0.0)), sim)
    sim.cut(idx)
    commands.apply(commands.Grab(idx, (0.0, 0.0, 0.0)), sim)  # all gone: nothing pulled
    assert sim.control.local_idx.size == 0


def test_grab_message_round_trips_and_maps_to_the_command():
    msg = protocol.Grab(indices=np.array([3, 4], np.int32), target=(0.1, 0.2, 0.3))
    back = protocol.decode(protocol.encode(msg), sender="client")
    command = commands.from_message(back)
    assert isinstance(command, commands.Grab)
    np.testing.assert_array_equal(command.indices, [3, 4])
    np.testing.assert_allclose(command.target, [0.1, 0.2, 0.3])


def _drag_message(phase: str, start, end, owner: str, name: str) -> dict:
    """The ``SceneNodeDragMessage`` viser's browser client sends for a left-button drag on the
    node ``name`` of the scene ``owner`` ("": the server's; a client id: that browser's own)."""
    return {
        "type": "SceneNodeDragMessage",
        "phase": phase,
        "name": name,
        "instance_index": None,
        "start_position": tuple(float(v) for v in start),
        "start_screen_pos": (320.0, 240.0),
        "end_position": tuple(float(v) for v in end),
        "end_screen_pos": (320.0, 200.0),
        "button": "left",
        "modifier": None,
        "owner": owner,
    }


def test_a_browser_drag_grabs_the_body_and_mouse_up_lets_go():
    from test_server_app import RawClient

    with viewer_server() as (app, loop):
        client = RawClient(app.port)
        try:
            wait_for(lambda: "/body/mesh/0" in app.node_names(), what="the mesh node")
            name = app.drag_node_names()[0]  # the skinned mesh's hull (grab_hull)
            wait_for(lambda: loop.at_rest, timeout=30, what="the body to settle")
            before = positions(loop)
            # the scope of the nodes the browser sees: the server's (one view shared by all)
            owner = "" if not app.view().shown else str(next(iter(app.server.get_clients())))
            top = int(np.argmax(before[:, 1]))
            grab_point = before[top]
            target = grab_point + [0.0, 0.4, 0.0]
            client.send(_drag_message("start", grab_point, grab_point, owner, name))
            wait_for(lambda: app._grab is not None, what="the grab to start")
            idx = app._grab.indices
            assert top in idx and len(idx) > 1
            for i in range(1, 6):  # the pointer moves up (viser throttles updates to ~20 Hz)
                client.send(
                    _drag_message("update", grab_point, grab_point + [0, 0.08 * i, 0], owner, name)
                )
                time.sleep(0.05)
            np.testing.assert_allclose(app._grab.target, target, atol=1e-6)

            def lifted() -> float:
                return float((positions(loop) - before)[idx, 1].mean())

            wait_for(lambda: lifted() > 0.1, timeout=10, what="the grabbed particles to rise")
            assert app._grab.sent >= 5  # re-sent every frame, computed from the state each time
            held = loop.submit(lambda sim: sim.control.local_idx.copy()).result(5)
            np.testing.assert_array_equal(np.sort(held), np.sort(idx))
            client.send(_drag_message("end", grab_point, target, owner, name))
            wait_for(lambda: app._grab is None, what="the grab to end")
            wait_for(
                lambda: loop.submit(lambda sim: sim.control.local_idx.size).result(5) == 0,
                what="the spring to be released",
            )
            assert app.drag_phases[0] == "start" and app.drag_phases[-1] == "end"
        finally:
            client.close()
