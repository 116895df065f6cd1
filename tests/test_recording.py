"""Recordings that play without a server: ``softbody run SCENE --record FILE`` writes viser's
``.viser`` format (or one self-contained ``.html`` page); a real chromium (Debian's, via
playwright) plays it from a plain static file server on loopback, and the body moves."""

from __future__ import annotations

import functools
import http.server
import io
import threading
import time

import numpy as np
import pytest
from conftest import CHROMIUM_ARGS, require_chromium
from live import ViserClient, wait_for

from softbody_server.cli import main


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ("{tmp}", "is a folder"),
        ("{tmp}/drop.mp4", "must end in .viser or .html"),
        ("{tmp}/no/such/drop.viser", "does not exist"),
        ("", "empty path"),
    ],
)
def test_bad_record_paths_are_one_line(tmp_path, capsys, value, message):
    assert main(["run", "drop", "--record", value.format(tmp=tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("softbody: error: --record") and message in err[0]
    assert not list(tmp_path.rglob("*.viser"))


@pytest.mark.parametrize(
    ("extra", "message"),
    [(["--record-fps", "0"], "--record-fps"), (["--texture", "plaid"], "--texture 'plaid'")],
)
def test_bad_record_options_are_one_line(tmp_path, capsys, extra, message):
    assert main(["run", "drop", "--record", str(tmp_path / "a.viser"), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """``drop`` (a sphere falling 0.6 m onto the floor) for 1.5 s, as .viser and as .html."""
    folder = tmp_path_factory.mktemp("recording")
    for name in ("drop.viser", "drop.html"):
        argv = ["run", "drop", "--seconds", "1.5", "--record", str(folder / name),
                "--texture", "checker", "--record-fps", "20"]  # fmt: skip
        assert main(argv) == 0
    return folder


def test_the_recording_holds_every_frame_and_the_body_moves(recording):
    from softbody_server.record import read_recording

    rec = read_recording(recording / "drop.viser")
    assert rec["durationSeconds"] == pytest.approx(1.5, abs=0.011)
    times = sorted({t for t, m in rec["messages"] if m["type"] == "SceneNodeUpdateMessage"})
    assert len(times) == pytest.approx(1.5 * 20, abs=1)  # one update per recorded frame
    assert np.all(np.diff(times) > 0.04)  # every 1/20 s of simulated time
    meshes = [m for _, m in rec["messages"] if m["type"] == "MeshMessage"]
    assert meshes and all(m["name"].startswith("/body/mesh/") for m in meshes)
    html = (recording / "drop.html").read_text()
    assert "__VISER_EMBED_DATA__" in html


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):  # noqa: ARG002 - no request log on stderr
        pass


@pytest.fixture(scope="module")
def static_server(recording):
    """A plain static file server on loopback over the recording's folder, with viser's client
    copied in as index.html: nothing of softbody runs behind it."""
    from softbody_server.record import write_player

    write_player(recording)
    handler = functools.partial(_Quiet, directory=str(recording))
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}"
    httpd.shutdown()
    httpd.server_close()


def _checker_rows(page) -> tuple[float, float]:
    """(fraction of a central strip of the page showing the checker's blue or yellow, their
    mean row [px]). The strip (the middle fifth of the columns, above the playback bar) leaves
    out viser's notices (top left) and its blue progress bar (bottom)."""
    from PIL import Image

    shot = page.screenshot(timeout=120_000)
    rgb = np.asarray(Image.open(io.BytesIO(shot)).convert("RGB"), int)
    h, w, _ = rgb.shape
    rgb = rgb[: h - 50, int(0.4 * w) : int(0.6 * w)]
    r, b = rgb[..., 0], rgb[..., 2]
    body = (b > r + 60) | (r > b + 60)
    if not body.any():
        return 0.0, float("nan")
    return float(body.mean()), float(np.argwhere(body)[:, 0].mean())


def _settled(page, timeout: float = 60.0) -> tuple[float, float]:
    """:func:`_checker_rows` once two shots 0.5 s apart agree (a loaded machine draws the
    scrubbed frame late)."""
    end = time.monotonic() + timeout
    last = _checker_rows(page)
    while True:
        time.sleep(0.5)
        now = _checker_rows(page)
        if abs(now[0] - last[0]) < 1e-3 and abs(now[1] - last[1]) < 0.5:
            return now
        assert time.monotonic() < end, f"the view never settled: {last} -> {now}"
        last = now


def _play_and_scrub(browser, url: str) -> None:
    page = browser.new_page(viewport={"width": 800, "height": 600})
    page.goto(url, timeout=60_000)
    page.locator("canvas[data-engine]").wait_for(timeout=60_000)
    # it plays by itself: the player's clock moves (no screenshots while it plays: software
    # WebGL on a loaded machine can take tens of seconds for one)
    clock = page.locator('input[inputmode="decimal"]').first
    clock.wait_for(timeout=60_000)
    first = clock.input_value()
    wait_for(lambda: clock.input_value() != first, 60, "the playback clock", interval=0.2)
    # pause (space over the view), then scrub: the sphere falls 0.6 m and lands
    page.mouse.click(700, 300)
    page.keyboard.press("Space")
    rows: dict[str, list[float]] = {}
    for t in ("0", "0.2", "1.4", "0"):
        clock.fill(t)
        clock.press("Enter")
        page.mouse.click(700, 300)  # off the field (a space typed there would not pause)
        share, row = _settled(page)
        assert share > 0.01, (url, t, share)
        rows.setdefault(t, []).append(row)
    assert rows["0"][0] < rows["0.2"][0] - 10 < rows["1.4"][0] - 70, (url, rows)
    assert abs(rows["0"][1] - rows["0"][0]) < 3, (url, rows)  # the same frame again
    page.close()


@pytest.mark.browser
@pytest.mark.slow
def test_chromium_plays_the_recording_from_a_static_server_and_the_body_moves(
    static_server, recording
):
    executable = require_chromium()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS)
        try:
            _play_and_scrub(browser, f"{static_server}/?playbackPath=/drop.viser")
            # the self-contained page, opened from disk
            _play_and_scrub(browser, (recording / "drop.html").as_uri())
        finally:
            browser.close()


class _Browser(ViserClient):
    """A viser client (:class:`live.ViserClient`) that keeps the files the server sends it."""

    def __init__(self, port: int):
        self.starts: dict[str, dict] = {}
        self.parts: dict[str, dict[int, bytes]] = {}
        super().__init__(port)

    def on_messages(self, messages: list[dict]) -> None:
        for m in messages:
            if m.get("type") == "FileTransferStartDownload":
                self.starts[m["transfer_uuid"]] = m
            elif m.get("type") == "FileTransferPart":
                content = m["content"]
                assert isinstance(content, bytes), type(content)  # sent inline
                self.parts.setdefault(m["transfer_uuid"], {})[m["part_index"]] = content

    def click(self, handle) -> None:
        self.set_value(handle, True)

    def files(self) -> dict[str, bytes]:
        out = {}
        for uuid, start in self.starts.items():
            parts = self.parts.get(uuid, {})
            if len(parts) == start["part_count"]:
                out[start["filename"]] = b"".join(bytes(parts[i]) for i in range(len(parts)))
        return out


@pytest.mark.slow
def test_the_viewers_record_button_downloads_a_recording_of_the_moving_body(tmp_path):
    from live import viewer_server

    from softbody_server.record import RECORD_LABEL, STOP_LABEL, read_recording
    from softbody_server.runtime import commands

    with viewer_server() as (app, loop):
        browser = _Browser(app.port)
        try:
            wait_for(lambda: app.node_names(), what="the body's nodes")
            wait_for(lambda: loop.at_rest, timeout=60, what="the body at rest")
            browser.click(app.gui_record)
            wait_for(lambda: app.gui_record.label == STOP_LABEL, what="recording")
            time.sleep(0.5)  # at rest: nothing is streamed, the clock runs on
            everything = np.arange(loop.topology.particle_count)
            loop.send(commands.SetLocalForce(everything, np.array([0.0, 0.0, -2.0]))).result(5)
            time.sleep(0.6)
            loop.send(commands.ClearLocalForce()).result(5)
            time.sleep(0.6)
            browser.click(app.gui_record)
            wait_for(lambda: browser.files(), what="the download")
            assert app.gui_record.label == RECORD_LABEL
        finally:
            browser.close()
    (name, data), *others = browser.files().items()
    assert not others and name.endswith(".viser")
    path = tmp_path / name
    path.write_bytes(data)
    rec = read_recording(path)
    assert 1.5 < rec["durationSeconds"] < 5.0
    # the live viewer streams the skinned mesh (bones + node pose; issue 14): the recording
    # holds what the browsers were sent, so the body's moves are bone and pose updates too
    moves = {"SceneNodeUpdateMessage", "SetBonePositionMessage", "SetPositionMessage",
             "SetOrientationMessage"}  # fmt: skip
    updates = [t for t, m in rec["messages"] if m["type"] in moves]
    body = ("MeshMessage", "SkinnedMeshMessage")
    meshes = [m["name"] for t, m in rec["messages"] if m["type"] in body and t == 0]
    assert meshes, "the recording starts with the body as it was"
    # the push streamed frames into it after the first 0.5 s at rest (t = 0: the scene's state
    # when recording began), as the frames were sent
    moving = sorted({t for t in updates if t > 0})
    assert len(moving) >= 10 and moving[0] > 0.4, moving[:5]
    assert moving[-1] - moving[0] > 0.5


def test_softbody_play_serves_the_recording_and_the_client(recording, tmp_path, capsys):
    import subprocess
    import sys
    import urllib.request
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    proc = subprocess.Popen(
        [sys.executable, "-m", "softbody_server", "play", str(recording / "drop.viser"),
         "--port", "0", "--duration", "60"],
        cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        line = proc.stdout.readline()
        assert line.startswith("play it: http://127.0.0.1:"), (line, proc.stderr.read())
        url = line.split()[2]
        base = url.split("/?")[0]
        with urllib.request.urlopen(url, timeout=10) as r:
            page = r.read()
        with urllib.request.urlopen(f"{base}/drop.viser", timeout=10) as r:
            data = r.read()
        from softbody_server.record import client_html

        assert page == client_html().read_bytes()
        assert data == (recording / "drop.viser").read_bytes()
    finally:
        proc.terminate()
        proc.wait(10)
    for bad, message in ((recording / "drop.html", "not a .viser file"),
                         (tmp_path / "none.viser", "no such file")):  # fmt: skip
        assert main(["play", str(bad)]) == 2
        assert message in capsys.readouterr().err
