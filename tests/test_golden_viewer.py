"""Golden: the frames a viewer receives for a scripted click are bit-identical across refactors.

A real viewer (viser, a raw client connected so it streams) on a paused 5-cell cube; a push
click through the viewer's own pick-and-command path, held for 10 single steps, released for
5, then a cut click and 5 more steps. Every frame's float32 arrays (positions, stresses, the
embedded mesh) and the topology after each step are compared with ``np.array_equal`` to
``tests/golden/viewer_click.npz``, recorded before the server/runtime restructuring; re-recorded
when the browser mesh became skinned meshes (issue 14: the mesh nodes' arrays are a bind pose,
bone poses and a node pose instead of every vertex; the frames themselves did not change).
Like ``tests/test_golden.py`` it stores the CPU it was recorded on and skips on another one
(the kernels use fastmath); re-recorded on 2026-12-24 on this machine's AMD EPYC from the
landed code (29350f9), whose results on it differ in the last float32 bits.

Re-record (only when a change of results is intended and explained):
``SOFTBODY_RECORD_GOLDEN=1 python -m pytest tests/test_golden_viewer.py``.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import golden_runs
import numpy as np
import pytest
from live import wait_for

from softbody_server.runtime import commands

GOLDEN = Path(__file__).parent / "golden" / "viewer_click.npz"
OUTPUTS = {"positions", "particle_stress", "spring_stress", "mesh", "energy"}
ORIGIN = np.array([0.5, 0.5, 3.0])
DIRECTION = np.array([0.0, 0.0, -1.0])


def _frame_arrays(frame) -> dict[str, np.ndarray]:
    topo = frame.topology
    return {
        "positions": np.array(frame.positions),
        "particle_stress": np.array(frame.particle_stress),
        "spring_stress": np.array(frame.spring_stress),
        "mesh_vertices": np.array(frame.mesh_vertices),
        "mesh_normals": np.array(frame.mesh_normals),
        "energy": np.array([frame.energy[k] for k in ("kinetic", "spring", "gravity", "total")]),
        "alive": np.array(topo.alive),
        "faces": np.array(topo.faces),
        "springs": np.array(topo.springs),
        "cells": np.array(topo.cells),
    }


def _next_frame(sub, after: float):
    """The first frame with a simulated time past ``after`` (a command's own frame may come
    first: it carries the state before the step)."""
    while True:
        frame = sub.wait(timeout=10)
        assert frame is not None, "no frame"
        if frame.sim_time > after:
            return frame


NODE_PROPS = ("vertices", "faces", "color", "opacity", "points", "colors", "point_size",
              "batched_positions", "batched_scales", "batched_colors", "batched_wxyzs",
              "skin_indices", "skin_weights", "bone_positions", "wxyz", "position")  # fmt: skip


def _node_arrays(app) -> dict[str, np.ndarray]:
    """What the viewer handed to viser: every body node's array properties (a skinned mesh's
    bind pose, weights, bone poses and node pose too), by node name."""
    out = {}
    for handle in app.body_nodes():
        for prop in NODE_PROPS:
            if hasattr(handle, prop) and getattr(handle, prop) is not None:
                out[f"{handle.name}:{prop}"] = np.array(getattr(handle, prop))  # a copy
        if getattr(handle, "bones", None):
            out[f"{handle.name}:bones"] = np.array([b.position for b in handle.bones])
    return out


def _views_built(app, mode: str) -> bool:
    """Every view the browsers are shown is in ``mode`` and built (no rebuild pending)."""
    with app._lock:
        shown = [v for v in (app.shared_view, *app.views.values()) if v.shown]
        return bool(shown) and all(v.mode == mode and not v.needs_rebuild for v in shown)


def _render_modes(app, loop, sub, t: float) -> dict[str, np.ndarray]:
    """Each render mode's nodes: as created from the current frame, then as updated by a step."""
    out = {}
    for mode, node in [("particles", "/body/particles"), ("springs", "/body/springs"),
                       ("cubes", "/body/cubes"), ("mesh", "/body/mesh/0")]:  # fmt: skip
        app.set_render_mode(mode)
        wait_for(lambda node=node: node in app.node_names(), what=f"{node} node")
        # The new mode's outputs mark the paused loop dirty: it publishes the current state
        # again within its 0.1 s wake, and the views are rebuilt from it. Wait for that, or the
        # step below may come first (then the rebuild is from the stepped frame: another bind
        # pose for the skinned mesh, which made this golden fail about one run in five).
        wait_for(lambda mode=mode: _views_built(app, mode), what=f"the views rebuilt as {mode}")
        for stage in ("created", "updated"):
            if stage == "updated":
                loop.send(commands.StepOnce()).result(10)
                t = _next_frame(sub, t).sim_time
                wait_for(lambda t=t: app._frame.sim_time >= t, what="the viewer's frame")
                wait_for(lambda t=t: app.applied_time() >= t, what="the frame applied")
            for name, value in _node_arrays(app).items():
                out[f"nodes/{mode}/{stage}/{name}"] = value
    return out


def record_click() -> dict[str, np.ndarray]:
    """Run the scripted click; returns the arrays to compare."""
    from test_server_app import RawClient

    from softbody_server.runtime.builder import default_builder, warm_up
    from softbody_server.runtime.loop import SimulationLoop
    from softbody_server.server.viewer import ViewerApp

    sim = default_builder("cube", resolution=5)
    warm_up(sim)
    sim.paused = True
    loop = SimulationLoop(sim, log_every=0).start()
    # The viewer copies the loop's ``paused`` into its checkbox, whose callback pauses the loop:
    # let the loop's stats say "paused" first, so the viewer never resumes it (no step may run
    # but the scripted ones).
    wait_for(lambda: loop.stats.paused, what="the loop's stats to say paused")
    app = ViewerApp(loop, port=0, source="cube", resolution=5, texture="checker")
    client = RawClient(app.port)
    out: dict[str, np.ndarray] = {}
    try:
        sub = loop.subscribe(OUTPUTS)
        wait_for(
            lambda: app._frame is not None and app._frame.positions is not None,
            what="the viewer's first frame",
        )
        first = sub.wait(timeout=10)
        t = first.sim_time
        assert t == 0.0
        frames = []
        app.gui_radius.value = 0.3  # a few particles of the 5-cell cube
        pushed = app.apply_ray(ORIGIN, DIRECTION, tool="push", hold=math.inf)
        out["pushed"] = np.asarray(pushed, np.int64)
        for step in range(20):
            if step == 10:
                app.release()
            if step == 15:
                wait_for(lambda t=t: app._frame.sim_time >= t, what="the viewer's latest frame")
                out["cut"] = np.asarray(app.apply_ray(ORIGIN, DIRECTION, tool="cut"), np.int64)
            loop.send(commands.StepOnce()).result(10)
            frame = _next_frame(sub, t)
            t = frame.sim_time
            frames.append(_frame_arrays(frame))
            # every frame applied in turn: the skinned stream's key frames depend on which
            # frames it was shown (a slow streamer that skipped one, e.g. while a kernel
            # compiled on a fresh cache, sent another bind pose and failed the golden)
            wait_for(lambda t=t: app.applied_time() >= t, what="the frame applied")
        out.update(_render_modes(app, loop, sub, t))
        sub.close()
    finally:
        client.close()
        app.stop()
        loop.stop()
    for i, arrays in enumerate(frames):
        for name, value in arrays.items():
            out[f"{i:02d}/{name}"] = value
    return out


def test_scripted_click_frames_are_bit_identical_to_the_golden():
    got = record_click()
    assert len(got["pushed"]) > 1 and len(got["cut"]) > 1
    if os.environ.get("SOFTBODY_RECORD_GOLDEN") == "1":
        GOLDEN.parent.mkdir(exist_ok=True)
        np.savez_compressed(GOLDEN, cpu=np.array(golden_runs.cpu_signature()), **got)
    golden = np.load(GOLDEN)
    if str(golden["cpu"]) != golden_runs.cpu_signature():
        pytest.skip("golden data recorded on another CPU (fastmath kernels): re-record there")
    assert sorted(set(golden.files) - {"cpu"}) == sorted(got)
    for name in got:
        assert golden[name].dtype == got[name].dtype, name
        assert np.array_equal(golden[name], got[name]), f"{name} differs from the golden"
