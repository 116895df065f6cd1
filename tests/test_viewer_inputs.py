"""Hostile viewer input (issue 13, items 1, 3 and 9), sent as a raw viser client would send it.

A browser can send any value for any control: viser casts it to the control's type and checks
neither options nor ranges. These tests speak viser's wire protocol directly (msgpack messages
over the websocket, as a modified browser would) against a real viewer and a real simulator.
"""

from __future__ import annotations

import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from live import viewer_server, wait_for
from test_server_app import RawClient

from softbody_server.assets import bundled_meshes
from softbody_server.server.viewer import uploads


@pytest.fixture(scope="module")
def viewer():
    with viewer_server() as (app, loop):
        client = RawClient(app.port)
        wait_for(lambda: app.node_names(), what="body nodes")
        yield app, loop, client
        client.close()


@pytest.fixture
def opened(tmp_path):
    """Every path under ``tmp_path`` this process opens (a Python audit hook)."""
    seen: list[str] = []
    root = str(tmp_path)

    def hook(event, args):
        if event == "open" and args and str(args[0]).startswith(root):
            seen.append(str(args[0]))

    sys.addaudithook(hook)  # hooks cannot be removed: this one only looks under tmp_path
    return seen


def test_a_path_for_the_model_or_texture_dropdown_is_refused_and_never_opened(
    viewer, tmp_path, opened, capfd
):
    app, loop, client = viewer
    mesh = tmp_path / "evil.ply"
    mesh.write_bytes(bundled_meshes()["sphere"].read_bytes())
    scene = tmp_path / "secret.toml"
    scene.write_text('first_key_is_secret = "leak"\n')
    volume = tmp_path / "volume.npy"
    np.save(volume, np.zeros((4, 4, 4, 3), np.uint8))
    opened.clear()
    sim, version = loop.simulator, loop.topology.version
    view = app.view()  # the raw client's own View and Texture controls
    model, texture = app.gui_model.value, view.gui_texture.value
    n = len(client.notifications)
    client.set_value(app.gui_model, str(mesh))
    client.set_value(app.gui_model, str(scene))
    client.set_value(view.gui_texture, str(volume))
    notes = client.notified(n + 3)[n:]
    time.sleep(0.3)
    assert opened == []  # not even opened: the value is checked against the choices first
    assert loop.simulator is sim and loop.topology.version == version
    assert app.gui_model.value == model and view.gui_texture.value == texture  # put back
    assert all("rejected" in title and "not one of the choices" in body for title, body in notes)
    assert not any("leak" in body or "first_key" in body for _, body in notes)
    assert "Traceback" not in capfd.readouterr().err


@pytest.mark.parametrize(
    "control, value",
    [
        ("gui_grid", 120),  # GUI max 48: a 285k-particle body
        ("gui_k", float("inf")),
        ("gui_k", -5.0),
        ("gui_radius", 1e9),
        ("gui_neighbours", "abc"),  # was a ValueError traceback in viser's thread pool
        ("gui_integrator", "euler-of-doom"),
        ("gui_mode", "evil"),  # was a UserError traceback in viser's thread pool
        ("gui_tool", "delete-everything"),
    ],
)
def test_out_of_range_or_unknown_values_are_refused_with_a_notice(viewer, control, value, capfd):
    app, loop, client = viewer
    # a shared control, or one of the browser's own (render mode, texture)
    handle = getattr(app, control) if hasattr(app, control) else getattr(app.view(), control)
    before = handle.value
    params = dict(loop.params)
    n = len(client.notifications)
    client.set_value(handle, value)
    title, body = client.notified(n + 1)[n]
    assert "rejected" in title and ("outside" in body or "not one of the choices" in body)
    wait_for(lambda: handle.value == before, what="the control put back")
    assert app.panel.value(handle) == before
    assert dict(loop.params) == params
    assert "Traceback" not in capfd.readouterr().err


def test_a_value_viser_cannot_even_cast_is_refused_before_viser_sees_it(viewer, capfd, caplog):
    # int(nan) for the integer grid slider used to fail inside viser's own message handler.
    app, loop, client = viewer
    before = app.gui_grid.value
    n = len(client.notifications)
    client.set_value(app.gui_grid, float("nan"))
    title, body = client.notified(n + 1)[n]
    assert title == "grid size rejected" and "outside" in body
    assert app.gui_grid.value == before and app.panel.value(app.gui_grid) == before
    time.sleep(0.2)
    assert "cannot convert" not in capfd.readouterr().err + caplog.text


def test_values_in_range_still_work(viewer):
    app, loop, client = viewer
    client.set_value(app.gui_k, 123.0)
    wait_for(lambda: loop.params["stiffness"] == 123.0, what="stiffness from the browser")
    client.set_value(app.gui_neighbours, "18")
    wait_for(lambda: loop.params["neighbours"] == 18, what="18 neighbours")
    client.set_value(app.gui_neighbours, "26")
    wait_for(lambda: loop.params["neighbours"] == 26, what="26 neighbours")


def test_a_callback_that_fails_notifies_its_viewer_and_leaves_no_traceback(viewer, capfd):
    app, loop, client = viewer
    n = len(client.notifications)

    def broken(client, value):
        raise RuntimeError("a bug")

    handle = app.server.gui.add_button("broken")
    app.panel.on(handle, broken, what="broken control")
    client.send({"type": "GuiUpdateMessage", "uuid": handle._impl.uuid, "updates": {"value": True}})
    title, body = client.notified(n + 1)[n]
    assert title == "broken control failed" and "internal error (RuntimeError)" in body
    time.sleep(0.2)
    err = capfd.readouterr().err
    assert "Task failed with exception" not in err


# --------------------------------------------------------------------------------- uploads
def _start_upload(client, app, name: str, size: int, parts: int) -> str:
    transfer = uuid.uuid4().hex
    client.send({
        "type": "FileTransferStartUpload",
        "source_component_uuid": app.gui_upload._impl.uuid,
        "transfer_uuid": transfer,
        "filename": name,
        "mime_type": "application/octet-stream",
        "part_count": parts,
        "size_bytes": size,
    })  # fmt: skip
    return transfer


def _part(client, app, transfer: str, index: int, content: bytes) -> None:
    client.send({
        "type": "FileTransferPart",
        "source_component_uuid": app.gui_upload._impl.uuid,
        "transfer_uuid": transfer,
        "part_index": index,
        "content": content,
    })  # fmt: skip


def _in_flight(app) -> dict:
    return app.server.gui._current_file_upload_states


def test_an_upload_declared_over_the_limit_is_refused_at_its_first_message(viewer):
    app, _, client = viewer
    n = len(client.notifications)
    transfer = _start_upload(client, app, "huge.obj", 196 * 2**20, parts=200)
    title, body = client.notified(n + 1)[n]
    assert title == "Upload rejected"
    assert body == "huge.obj: 196.0 MiB exceeds the 20 MiB upload limit"  # the limit's unit
    assert transfer not in _in_flight(app)
    _part(client, app, transfer, 0, b"v 0 0 0\n" * 100_000)  # parts that follow are ignored
    time.sleep(0.2)
    assert transfer not in _in_flight(app)


def test_an_unfinished_upload_cannot_hold_more_than_it_declared_or_the_limit(viewer):
    app, _, client = viewer
    n = len(client.notifications)
    # Declares 1 KiB, sends 2 MiB in the first of two parts: dropped at once.
    liar = _start_upload(client, app, "liar.obj", 1024, parts=2)
    _part(client, app, liar, 0, b"\0" * 2**21)
    title, body = client.notified(n + 1)[n]
    assert "more than it declared" in body and liar not in _in_flight(app)
    # Two honest-looking unfinished uploads of 15 MiB each: together over the 20 MiB limit.
    a = _start_upload(client, app, "a.obj", 15 * 2**20, parts=2)
    b = _start_upload(client, app, "b.obj", 15 * 2**20, parts=2)
    _part(client, app, a, 0, b"\0" * (11 * 2**20))
    _part(client, app, b, 0, b"\0" * (11 * 2**20))
    client.notified(n + 2)
    wait_for(lambda: a not in _in_flight(app) and b not in _in_flight(app), what="dropped")
    assert "unfinished uploads hold more than the 20 MiB limit" in client.notifications[-1][1]


@pytest.mark.parametrize(
    "name, reason",
    [("x" * 300 + ".obj", "longer than 255 bytes"), ("evil\x00.obj", "NUL byte")],
)
def test_upload_names_that_cannot_be_file_names_get_a_notice(viewer, name, reason, capfd):
    app, _, client = viewer
    n = len(client.notifications)
    _start_upload(client, app, name, 100, parts=1)  # refused while it arrives ...
    wait_for(lambda: any(reason in b for _, b in client.notifications[n:]), what="the notice")
    m = len(app.events)
    app.upload_mesh(name, b"v 0 0 0\n")  # ... and if it ever completed
    assert len(app.events) == m + 1 and reason in app.events[-1]
    assert "Traceback" not in capfd.readouterr().err


def _upload_dirs() -> set[Path]:
    return set(Path(tempfile.gettempdir()).glob("softbody-upload-*"))


def test_uploaded_files_are_deleted_once_refused_or_replaced_and_notices_hide_paths(
    viewer, tmp_path, monkeypatch
):
    app, loop, _ = viewer
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # not the /tmp other tests share
    before = _upload_dirs()
    assert before == set()
    bad = [
        ("broken.ply", b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n"),
        ("noise.stl", bytes(range(256)) * 8),
        ("empty.obj", b"# nothing\n"),
    ]
    for name, content in bad:
        m = len(app.events)
        app.upload_mesh(name, content)
        note = app.events[m]
        assert "rejected" in note and name in note
        assert tempfile.gettempdir() not in note and "softbody-upload-" not in note, note
    app.upload_texture("bad.npy", b"\x93NUMPY garbage")
    assert tempfile.gettempdir() not in app.events[-1]
    assert _upload_dirs() == before  # refused: nothing left behind
    old = loop.simulator
    app.upload_mesh("ball.ply", bundled_meshes()["sphere"].read_bytes())
    wait_for(lambda: loop.simulator is not old, what="the uploaded body")
    wait_for(lambda: len(_upload_dirs() - before) == 1, what="the current body's file")
    current = loop.simulator
    app.reload("cube")  # another body replaces the upload: its file goes
    wait_for(lambda: loop.simulator is not current, what="the cube")
    wait_for(lambda: _upload_dirs() == before, what="the upload deleted")
    m = len(app.events)
    volume = tempfile.NamedTemporaryFile(suffix=".npy", delete=False)
    np.save(volume, np.full((4, 4, 4, 3), 200, np.uint8))
    volume.close()
    app.upload_texture("mine.npy", Path(volume.name).read_bytes())
    Path(volume.name).unlink()
    assert app.texture_name == "mine.npy" and len(app.events) == m  # loaded ...
    assert _upload_dirs() == before  # ... and its file is gone
    assert uploads.size_text(20 * 2**20) == "20.0 MiB"


def test_a_watchdog_event_reaches_every_viewer_through_the_loop_stats(viewer):
    from softbody_server.runtime import commands

    app, loop, client = viewer
    n = len(client.notifications)
    params = {k: loop.params[k] for k in ("stiffness", "substeps", "integrator")}
    # the explicit integrator (the default "auto" would pick vbd, which is stable there)
    blow_up = {"stiffness": 1e7, "substeps": 1, "integrator": "semi-implicit-euler"}
    loop.send(commands.SetParams(blow_up)).result(10)
    wait_for(lambda: loop.stats.paused and loop.stats.events, what="the watchdog")
    wait_for(lambda: any(t == "Watchdog" for t, _ in client.notifications[n:]), what="notice")
    body = next(b for t, b in client.notifications[n:] if t == "Watchdog")
    # the cause: k = 1e7 at one substep blows up (a diverged coordinate, or NaN first when the
    # volume term's cubic forces run away within the frame)
    assert ("diverged" in body or "non-finite" in body) and "paused" in body
    wait_for(lambda: app.gui_pause.value, what="the pause box to show it")
    loop.send(commands.SetParams(params)).result(10)
    loop.send(commands.Reset()).result(10)
    loop.send(commands.SetPaused(False)).result(10)
    wait_for(lambda: not loop.stats.paused and not loop.stats.events, what="running again")


def test_the_default_pick_radius_covers_a_cell_and_a_half(viewer):
    from softbody_server.server.viewer.panel import pick_radius

    app, loop, _client = viewer
    cell = float(loop.topology.cell_size)
    assert app.gui_radius.value >= 1.5 * cell - 1e-9
    assert pick_radius(0.2) == 0.3 and pick_radius(0.01) == 0.08


def test_every_live_parameter_has_a_browser_control_made_from_the_schema(viewer):
    """Issue 9: a live schema entry needs no GUI code: the panel lists some by hand and makes
    a control for every other one (kinds float, int, bool, choice) from the schema's range."""
    from softbody_server.params import LIVE, SCHEMA
    from softbody_server.server.viewer.panel import HAND_LISTED

    app, loop, client = viewer
    more = app.panel.gui_more
    for name in LIVE:
        if SCHEMA[name].kind in ("float", "int", "bool", "choice"):
            assert name in HAND_LISTED or name in more, name
    assert {"drag", "dt", "volume_stiffness", "implicit_max_iterations"} <= set(more)
    assert SCHEMA["drag"].lo <= more["drag"].min < more["drag"].max <= SCHEMA["drag"].hi
    client.set_value(more["drag"], 0.25)
    wait_for(lambda: loop.params["drag"] == 0.25, what="drag from a schema-made slider")
    client.set_value(more["implicit_max_iterations"], 77)
    wait_for(lambda: loop.params["implicit_max_iterations"] == 77, what="an int parameter")
    n = len(client.notifications)
    client.set_value(more["drag"], -1.0)  # outside the schema's range: refused, kept
    title, _ = client.notified(n + 1)[n]
    assert "drag" in title and loop.params["drag"] == 0.25
