"""Recordings that a browser plays without a running simulation (viser's scene serializer).

``softbody run SCENE --record FILE`` (and :class:`Recorder` from Python) draws the body with the
browser viewer's own scene nodes (:class:`~softbody_server.server.viewer.nodes.BodyNodes`: the
textured mesh split per palette colour, or the stress-coloured lattice cubes of a body without
a mesh) on a private, loopback-only viser server that no browser connects to, and records every
scene message with viser's ``get_scene_serializer()`` / ``insert_sleep()`` / ``serialize()``.

Two kinds of file:

- ``FILE.viser``: viser's recording format (zstd-compressed msgpack). viser's static client
  plays it: serve a folder holding the client's ``index.html`` (:func:`client_html`, shipped in
  the viser wheel) and the recording from any static file server, and open
  ``http://HOST:PORT/?playbackPath=/FILE.viser`` (:func:`write_player` copies the client).
- ``FILE.html``: one self-contained page (the client with the recording inside, viser's
  ``as_html``): open it from disk or any web server.

Frames are recorded at ``fps`` (default 30 per simulated second) and played at their simulated
times: one simulated second plays in one second.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import shutil
import threading
import time
from pathlib import Path

import numpy as np

from softbody_server.errors import UserError

SUFFIXES = (".viser", ".html")
MAX_FPS = 120.0
MAX_LIVE_SECONDS = 60.0
"""A viewer's recording stops by itself after this long [s] ..."""
MAX_LIVE_BYTES = 256 * 2**20
"""... or once it holds this many bytes of arrays (the server keeps them until the download)."""
RECORD_LABEL = "Record (download .viser)"
STOP_LABEL = "Stop recording and download"

log = logging.getLogger("softbody.server")


def check_path(value: str | Path, label: str = "--record") -> Path:
    """``value`` as a recording path: ``.viser`` or ``.html``, in an existing folder, not a
    folder (raises :class:`UserError` in one line)."""
    path = Path(value)
    if str(value).strip() == "":
        raise UserError(f"{label}: empty path; name a file, e.g. body.viser")
    if path.is_dir():
        raise UserError(f"{label}: {value} is a folder; name a file, e.g. {path / 'body.viser'}")
    if path.suffix.lower() not in SUFFIXES:
        raise UserError(f"{label}: {value} must end in .viser or .html")
    if not path.parent.is_dir():
        raise UserError(f"{label}: folder {path.parent} does not exist")
    if not os.access(path.parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise UserError(f"{label}: {value} is not writable")
    return path


def check_texture(name: str, label: str = "--texture") -> str:
    """A bundled texture name or an existing ``.npy`` file (one-line :class:`UserError`)."""
    from softbody_server.assets import bundled_textures, is_file
    from softbody_server.textures.procedural import TEXTURE_NAMES

    names = sorted(set(bundled_textures()) | set(TEXTURE_NAMES))
    if str(name) in names or (str(name).endswith(".npy") and is_file(name)):
        return str(name)
    raise UserError(f"{label} {str(name)[:80]!r}: not one of {', '.join(names)} nor a .npy file")


def read_recording(path: str | Path) -> dict:
    """A ``.viser`` file's contents: ``durationSeconds``, ``messages`` (``[(time, message)]``),
    ``viserVersion``, ``binaryBufferLengths`` (checks and scripts; the browser plays it)."""
    import msgspec
    import zstandard

    data = Path(path).read_bytes()
    inner = int.from_bytes(data[:8], "little")
    raw = zstandard.ZstdDecompressor().decompress(data[8:], max_output_size=inner)
    n = int.from_bytes(raw[:8], "little")
    return msgspec.msgpack.decode(raw[8 : 8 + n])


def client_html() -> Path:
    """viser's static client build (one ``index.html``) that plays ``.viser`` recordings."""
    import viser

    path = Path(viser.__file__).parent / "client" / "build" / "index.html"
    if not path.is_file():
        raise UserError(f"viser's client build is missing ({path.name}); reinstall viser")
    return path


def write_player(folder: str | Path) -> Path:
    """Copy viser's static client into ``folder`` as ``index.html`` (serve the folder, open
    ``/?playbackPath=/NAME.viser``); returns the copy."""
    folder = Path(folder)
    if not folder.is_dir():
        raise UserError(f"{folder}: not a folder")
    out = folder / "index.html"
    shutil.copyfile(client_html(), out)
    return out


class Recorder:
    """Records a simulator's frames into a ``.viser`` or ``.html`` file.

    ``Recorder(path, fps=30, texture="marble", mode="mesh")``; :meth:`capture(simulator)` after
    each ``step()`` (it keeps the frames due at ``fps``), :meth:`close` writes the file and
    returns ``{"path", "frames", "seconds", "bytes"}`` (also ``result``). As a context
    manager it writes the file on a normal exit. The simulator is only read.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        fps: float = 30.0,
        texture: str = "marble",
        mode: str = "mesh",
    ) -> None:
        import viser

        from softbody_server.server.viewer.nodes import RENDER_MODES, BodyNodes

        self.path = check_path(path, "record")
        if not (isinstance(fps, int | float) and 0 < fps <= MAX_FPS):
            raise UserError(f"record fps: must be in (0, {MAX_FPS:g}] (got {fps!r})")
        if mode not in RENDER_MODES:
            raise UserError(f"record mode {mode!r}: choose from {', '.join(RENDER_MODES)}")
        from softbody_server.textures import load_texture

        self._volume = load_texture(check_texture(texture, "record texture"))
        self.fps = float(fps)
        self.mode = mode
        self.frames = 0
        with _quiet():  # viser prints its address box: nobody is to connect to this one
            self._server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
        self._server.scene.set_up_direction("+y")
        self._serializer = self._server.get_scene_serializer()
        # the plain mesh stream: a recording holds every vertex of every frame (exact, no bones)
        self._nodes = BodyNodes(
            self._server.scene, lambda event: None, self._mesh_parts, mesh_stream="plain"
        )
        self._parts = None
        self._topology = None
        self._topology_key = None
        self._next_time = None
        self._first_time = None
        self._last_time = None
        self._framed = False
        self._closed = False
        #: what :meth:`close` wrote (``path``, ``frames``, ``seconds``, ``bytes``), else None
        self.result: dict | None = None

    # ---------------------------------------------------------------------------- frames
    def _mesh_parts(self, topo):
        from softbody_server.server.viewer.palette import make_palette, split_by_palette
        from softbody_server.textures import sample_trilinear

        if self._parts is None or self._parts[0] != topo.version:
            colours = sample_trilinear(self._volume, topo.rest_vertices)
            palette = make_palette(colours, topo.faces)
            self._parts = (topo.version, split_by_palette(colours, topo.faces, palette))
        return self._parts[1]

    def _frame(self, sim):
        from softbody_server.runtime.frames import Frame, LazyMesh, LoopStats, topology_of

        key = int(sim.topology_version)
        if self._topology is None or self._topology_key != key:
            self._topology_key = key
            self._topology = topology_of(sim, self.frames + 1)  # a new version: new nodes
        return Frame(
            index=self.frames + 1,
            sim_time=float(sim.time),
            wall_time=0.0,
            topology=self._topology,
            stats=LoopStats(),
            positions=np.array(sim.positions, np.float32),
            particle_stress=np.array(sim.particle_stress(), np.float32),
            spring_stress=np.array(sim.spring_stress(), np.float32),
            mesh=LazyMesh.of(sim),
        )

    def capture(self, sim, *, force: bool = False) -> bool:
        """Record the simulator's current state if a frame is due (every ``1/fps`` simulated
        seconds; ``force``: now). Returns whether it recorded."""
        if self._closed:
            raise UserError(f"{self.path}: the recording is already written")
        t = float(sim.time)
        if not force and self._next_time is not None and t + 1e-9 < self._next_time:
            return False
        frame = self._frame(sim)
        if not self._framed:
            from softbody_server.server.viewer.nodes import frame_body

            frame_body(self._server, frame.topology)
            self._framed = True
        if self._last_time is not None:
            self._serializer.insert_sleep(max(t - self._last_time, 0.0))
        if self._nodes.version != frame.topology.version:
            self._nodes.rebuild(frame, self.mode, mesh_with_lattice=False)
        else:
            self._nodes.update(frame)
        if self._first_time is None:
            self._first_time = t
        self._last_time = t
        period = 1.0 / self.fps  # on a fixed schedule (not t + period: frames come every dt)
        due = t + period if self._next_time is None else self._next_time + period
        self._next_time = due if due > t else t + period
        self.frames += 1
        return True

    def close(self) -> dict:
        """Write the file (once); returns what was written."""
        if self._closed:
            raise UserError(f"{self.path}: the recording is already written")
        self._closed = True
        try:
            if self.path.suffix.lower() == ".html":
                data = self._serializer.as_html().encode("utf-8")
            else:
                data = self._serializer.serialize()
            try:
                self.path.write_bytes(data)
            except OSError as exc:
                raise UserError(f"record: cannot write {self.path}: {exc.strerror}") from None
        finally:
            self._stop_server()
        seconds = 0.0 if self._last_time is None else self._last_time - self._first_time
        self.result = {
            "path": str(self.path),
            "frames": self.frames,
            "seconds": seconds,
            "bytes": len(data),
        }
        return self.result

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if not self._closed:
            if exc_type is None:
                self.close()
            else:
                self._closed = True
                self._stop_server()

    def _stop_server(self) -> None:
        with _quiet():
            self._server.stop()


def _quiet():
    return contextlib.redirect_stdout(io.StringIO())


class LiveRecording:
    """What a running viser server broadcasts to every browser, recorded from now on (the
    browser viewer's Record button): the current scene, then every scene message at its wall
    time. A ticker thread advances the recording's clock every ``tick`` seconds and stops
    recording after :data:`MAX_LIVE_SECONDS` or :data:`MAX_LIVE_BYTES`."""

    def __init__(self, server, *, tick: float = 0.01) -> None:
        self._serializer = server.get_scene_serializer()
        self._start = time.perf_counter()
        self._clock = 0.0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.full = False
        self._thread = threading.Thread(
            target=self._tick, args=(tick,), name="softbody-record", daemon=True
        )
        self._thread.start()

    @property
    def seconds(self) -> float:
        return self._clock

    def _tick(self, tick: float) -> None:
        checked = 0.0
        while not self._stop.wait(tick):
            with self._lock:
                if self._stop.is_set():
                    return
                now = time.perf_counter() - self._start
                self._serializer.insert_sleep(max(now - self._clock, 0.0))
                self._clock = now
                if now - checked > 0.25:
                    checked = now
                    held = sum(b.nbytes for b in self._serializer._binary_buffers)
                    if now > MAX_LIVE_SECONDS or held > MAX_LIVE_BYTES:
                        self.full = True
                        return  # the clock stops; messages still land at its last time

    def stop(self) -> bytes:
        """Stop and return the ``.viser`` file's bytes."""
        with self._lock:
            self._stop.set()
        self._thread.join(2.0)
        return self._serializer.serialize()


def attach_record_button(panel, server, button) -> None:
    """Wire the viewer's Record button: the first click starts a :class:`LiveRecording`, the
    next stops it and sends the ``.viser`` file to that browser as a download (``panel``: the
    viewer's :class:`~softbody_server.server.viewer.panel.Panel`, for its input gate and
    notifications)."""
    state: dict = {"recording": None}

    def toggle(client, _value) -> None:
        recording = state["recording"]
        if recording is None:
            state["recording"] = LiveRecording(server)
            button.label = STOP_LABEL
            panel._notify(
                client,
                "Recording",
                f"what every viewer sees, up to {MAX_LIVE_SECONDS:g} s; click again to stop "
                "and download the .viser file",
                error=False,
            )
            return
        state["recording"] = None
        button.label = RECORD_LABEL
        data = recording.stop()
        name = f"softbody-{time.strftime('%Y%m%d-%H%M%S')}.viser"
        log.info("recording of %.1f s, %d bytes, sent to a viewer", recording.seconds, len(data))
        client.send_file_download(name, data)
        panel._notify(
            client,
            "Recording saved",
            f"{name}: {recording.seconds:.1f} s, {len(data) / 1e6:.1f} MB; play it with "
            "viser's static client (?playbackPath=)",
            error=False,
        )

    panel.on(button, toggle, what="record")
