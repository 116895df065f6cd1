"""The browser viewer: a viser server showing the loop's frames, turning GUI input into commands.

Threads: the :class:`~softbody_server.runtime.loop.SimulationLoop` steps the physics; this
module's *streamer* thread waits for the newest frame and writes it into viser scene nodes inside
``server.atomic()`` (so a frame is applied at once); viser's own event loop serialises and sends
per client, coalescing updates of the same property, so a slow or vanished browser only receives
fewer frames and never slows the physics or the other browsers. GUI callbacks (viser's thread
pool) pass the panel's gate (:mod:`.panel`: every value checked, every failure reported to its
viewer) and only send commands.

The viewer reads the simulation only through frames, the loop's published snapshots (topology,
parameters, stats with the watchdog events) and command results; it never touches the simulator.
Render modes: :mod:`.nodes`; texture colours: :mod:`.palette`; clicks: :mod:`.picking`;
uploads: :mod:`.uploads`.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from softbody_server.errors import UserError
from softbody_server.runtime import commands
from softbody_server.runtime.builder import default_builder
from softbody_server.runtime.frames import Frame
from softbody_server.runtime.loop import SimulationLoop
from softbody_server.server.viewer import uploads
from softbody_server.server.viewer.forces import ForcePanel
from softbody_server.server.viewer.nodes import RENDER_MODES, frame_body, outputs_for
from softbody_server.server.viewer.obstacles import ObstacleNodes
from softbody_server.server.viewer.panel import Panel
from softbody_server.server.viewer.picking import ClickTools
from softbody_server.server.viewer.stream import SceneStreamer, StreamStats
from softbody_server.server.viewer.views import TextureCache, View

log = logging.getLogger("softbody.server")


class ViewerApp(ForcePanel, ClickTools, SceneStreamer, uploads.UploadActions):
    """The viser GUI for one :class:`SimulationLoop`.

    Args:
        loop: a started (or about to be started) loop.
        host, port: where viser listens (port 0: any free port; viser also moves on when the port
            is taken, see :attr:`port`).
        source: what the current body was built from (mesh path / bundled name / scene).
        resolution: cells along the longest side the body was built with (GUI initial value).
        builder: ``builder(source, resolution=..., neighbours=...) -> Simulator``; runs on the
            simulation thread.
        texture: bundled texture name for the mesh colours.
        render_mode: initial render mode (:data:`RENDER_MODES`).
    """

    def __init__(
        self,
        loop: SimulationLoop,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        source: str = "bunny",
        resolution: int = 10,
        builder: Callable[..., object] = default_builder,
        texture: str = "marble",
        render_mode: str = "mesh",
        texture_repeat: float = 1.0,
        verbose: bool = False,
    ):
        import viser

        from softbody_server.assets import bundled_meshes, bundled_scenes, bundled_textures

        if render_mode not in RENDER_MODES:
            raise UserError(f"render mode {render_mode!r}: choose one of {', '.join(RENDER_MODES)}")
        self.loop = loop
        self.builder = builder
        self.source = str(source)
        self.meshes = bundled_meshes()
        self.textures = bundled_textures()
        # The view a browser starts with (each browser then has its own: views.View).
        self.render_mode = render_mode
        self.show_mesh_with_lattice = True
        self.texture_repeat = float(texture_repeat)
        self.texture_name = texture
        self._volume = self._load_texture(texture)
        self._lock = threading.RLock()  # guards scene nodes + the fields below
        self.views: dict[int, View] = {}  # client id -> its view
        self.texture_cache = TextureCache()
        self._frame: Frame | None = None
        self._applied_time = -1.0
        self._stop = threading.Event()
        self._click_token = 0
        self._upload: Path | None = None  # the current body's uploaded file (Reset re-reads it)
        self._watchdog_seen = 0
        self.stream = StreamStats()
        self.events: list[str] = []  # notifications shown (tests read it)
        self.status = ""  # the status line (set_status)
        self.last_pick: tuple | None = None  # (tool, indices, hit, ray direction)
        self.drag_phases: list[str] = []
        self.pushes = collections.deque(maxlen=1)  # ClickTools: pushes applied, newest
        self.param_touched: dict[str, float] = {}  # parameter -> when this GUI last changed it

        self.server = viser.ViserServer(host=host, port=port, label="softbody", verbose=verbose)
        self.server.scene.set_up_direction("+y")
        # the nodes every browser is sent while they all show the same (views.View)
        self.shared_view = View(None, self.server.scene, mode=self.render_mode,
                                mesh_with_lattice=self.show_mesh_with_lattice,
                                texture_name=self.texture_name, volume=self._volume,
                                repeat=self.texture_repeat, on_drag=self._on_node_drag,
                                cache=self.texture_cache)  # fmt: skip
        frame_body(self.server, loop.topology)
        self.obstacle_nodes = ObstacleNodes(self.server.scene)  # shared by every browser
        self.panel = Panel(self.server.gui, self._notify)
        self.panel.install(self.server, self._notify_id)
        self.upload_guard = uploads.UploadGuard(
            self.server, self._notify_id, limit=uploads.MAX_UPLOAD_BYTES
        )
        sources = list(self.meshes) + [f"{n}.toml" for n in bundled_scenes()]
        if self.source not in sources:
            sources.insert(0, self.source)
        self._build_gui(sources, resolution)
        self._seen_params = dict(loop.params)  # what the controls show (_follow_params)
        self.built_resolution = int(resolution)  # the grid the running body was built with
        self.subscription = loop.subscribe(set())
        self.server.scene.on_click()(self._on_scene_click)
        self.server.on_client_connect(self._add_view)
        self.server.on_client_disconnect(self._remove_view)
        self._update_outputs()
        self._thread = threading.Thread(target=self._stream, name="softbody-viser", daemon=True)
        self._thread.start()

    # -------------------------------------------------------------------------- lifecycle
    @property
    def host(self) -> str:
        return self.server.get_host()

    @property
    def port(self) -> int:
        return self.server.get_port()

    def stop(self) -> None:
        self._stop.set()
        self.subscription.close()
        self._thread.join(2.0)
        self.server.stop()
        uploads.discard(self._upload)

    # ---------------------------------------------------------------------------- helpers
    def _load_texture(self, name_or_path) -> np.ndarray:
        """The volume of a bundled texture name (one array per name, shared by the views that
        use it, so their nodes can be too) or of a ``.npy`` file."""
        from softbody_server.textures import load_texture

        bundled = getattr(self, "_bundled_volumes", None)
        if bundled is None:
            bundled = self._bundled_volumes = {}
        key = str(name_or_path)
        if key in self.textures:
            if key not in bundled:
                bundled[key] = load_texture(name_or_path)
            return bundled[key]
        return load_texture(name_or_path)

    def _notify(self, client, title: str, body: str, *, error: bool = True) -> None:
        self.events.append(f"{title}: {body}")
        log.info("%s: %s", title, body)
        targets = [client] if client is not None else list(self.server.get_clients().values())
        for c in targets:
            try:
                c.add_notification(
                    title, body, color="red" if error else "blue", auto_close_seconds=6.0
                )
            except Exception:  # a client that just left
                log.debug("notification to a client that left", exc_info=True)

    def _notify_id(self, client_id: int, title: str, body: str) -> None:
        client = self.server.get_clients().get(client_id)
        if client is not None:
            self._notify(client, title, body)

    def _report(self, future, client, what: str, *, upload: tuple | None = None):
        """Show a command's failure to the client that asked for it (a ``UserError``: its
        message, with an upload's server path replaced by its name)."""

        def done(f):
            exc = f.exception()
            if exc is None:
                return
            if isinstance(exc, UserError):
                text = (
                    str(exc) if upload is None else uploads.public(str(exc), upload[1], upload[0])
                )
                self._notify(client, f"{what} rejected", text)
            else:
                self._notify(client, f"{what} failed", f"internal error ({type(exc).__name__})")

        future.add_done_callback(done)
        return future

    def _update_outputs(self) -> None:
        """Subscribe to what the browsers' views need together (nothing without browsers)."""
        with self._lock:
            wanted: set[str] = set()
            for view in self.views.values():
                wanted |= outputs_for(
                    view.mode, self.loop.topology, mesh_with_lattice=view.mesh_with_lattice
                )
            self.subscription.outputs = wanted

    # ------------------------------------------------------------------- per-browser views
    def _add_view(self, client) -> None:
        """A browser connected: its own view (scene nodes, View and Texture controls), starting
        from the defaults."""
        try:
            with self._lock:
                view = View(client, client.scene, mode=self.render_mode,
                            mesh_with_lattice=self.show_mesh_with_lattice,
                            texture_name=self.texture_name, volume=self._volume,
                            repeat=self.texture_repeat, on_drag=self._on_node_drag,
                            cache=self.texture_cache)  # fmt: skip
                self._build_view_gui(view)
                self.views[client.client_id] = view
                # The broadcast nodes are not made again: viser replays their latest state (the
                # mesh, each bone's last move) to the new browser. Rebuilding them removed every
                # other browser's skinned meshes, and viser's client can throw in a removed
                # skinned mesh's cleanup and unmount the whole page
                # (scripts/probe_skinned_remove.py)
            self._update_outputs()
            self._refresh()
        except Exception:  # a browser that left while we built its view
            log.warning("could not set up a view for client %s", client.client_id, exc_info=True)

    def _remove_view(self, client) -> None:
        with self._lock:
            view = self.views.pop(client.client_id, None)  # the others' nodes stay (above)
        if view is not None:
            for handle in view.controls:
                self.panel.forget(handle)
        self._update_outputs()

    def _build_view_gui(self, view: View) -> None:
        """This browser's View and Texture folders (``client.gui``: only it sees them), above
        the shared ones."""
        panel, client = self.panel, view.client
        order = panel.gui_model_folder.order
        panel.build_view(RENDER_MODES, view.mode, gui=client.gui, into=view, order=order - 0.2,
                         mesh_with_lattice=view.mesh_with_lattice)  # fmt: skip
        panel.build_texture(list(self.textures), view.texture_name, view.repeat,
                            gui=client.gui, into=view, order=order - 0.1)  # fmt: skip
        on = panel.on
        on(view.gui_mode, lambda c, v: self.set_render_mode(v, c), what="render mode")
        on(view.gui_show_mesh, lambda c, v: self._set_show_mesh(v, c), what="mesh with lattice")
        on(view.gui_texture, lambda c, v: self.set_texture(v, c), what="texture")
        on(
            view.gui_texture_upload,
            lambda c, v: self._upload_texture(v.name, v.content, c),
            what="Texture",
        )
        on(view.gui_repeat, lambda c, v: self._set_repeat(v, c), what="texture repeat")
        view.controls = [view.gui_mode, view.gui_show_mesh, view.gui_texture,
                         view.gui_texture_upload, view.gui_repeat]  # fmt: skip

    def _views_of(self, client) -> list[View]:
        """The view of ``client`` (``None``: every browser's, and the default for new ones)."""
        if client is None:
            return list(self.views.values())
        view = self.views.get(client.client_id)
        return [] if view is None else [view]

    def view(self, client=None) -> View | None:
        """``client``'s view (``None``: the only browser's, or the first one's)."""
        if client is not None:
            return self.views.get(getattr(client, "client_id", client))
        return next(iter(self.views.values()), None)

    def set_status(self, text: str) -> None:
        """Show ``text`` (markdown) above the panel's folders in every browser, e.g. "compiling
        kernels (first run only)"; an empty text hides it."""
        self.status = text
        self.gui_status.content = text
        self.gui_status.visible = bool(text)

    def _refresh(self) -> None:
        self.loop.send(commands.Refresh())  # wake the stream if the body was at rest

    # -------------------------------------------------------------------------------- GUI
    def _build_gui(self, sources: list[str], resolution: int) -> None:
        panel = self.panel
        params = self.loop.params
        from softbody_server.params import INTEGRATOR_CHOICES
        from softbody_server.runtime.wire import body_global_strength

        integrators = list(INTEGRATOR_CHOICES)
        if str(params["integrator"]) not in integrators:
            integrators.insert(0, str(params["integrator"]))
        panel.build_status()
        panel.build_model(self.source, sources, resolution)
        panel.build_physics(params, integrators, self.loop.stats.paused, self.body_strength())
        cell = float(getattr(self.loop.topology, "cell_size", 0.0) or 0.0)
        panel.build_interaction(cell, body_global_strength(params))
        panel.build_stats()
        for name, handle in vars(panel).items():  # the controls, as app.gui_* (tests, scripts)
            if name.startswith("gui_"):
                setattr(self, name, handle)
        self._wire_physics()
        self._wire_forces()
        self._set_body_strength()  # the simulation's force_strength follows the slider
        on = panel.on
        for handle, what in (
            (panel.gui_grid, "grid size"),
            (panel.gui_tool, "click tool"),
            (panel.gui_radius, "pick radius"),
        ):
            on(handle, lambda client, value: None, what=what)  # checked, read when used
        on(panel.gui_reload, lambda c, v: self.reload(self.source, c), what="reload")
        on(panel.gui_model, lambda c, v: self.reload(v, c), what="model")
        on(panel.gui_upload, lambda c, v: self._upload_mesh(v.name, v.content, c), what="Upload")

    def _wire_physics(self) -> None:
        panel = self.panel

        def send(make, what):
            def action(client, value):
                self.param_touched[what] = time.monotonic()  # _follow_params leaves it be
                future = self.loop.send(make(value))
                if what == "global_strength":  # a force that is on takes the new strength
                    future.add_done_callback(lambda f: self._follow_global_strength())
                self._report(future, client, what)

            return action

        for handle, name, convert in (
            (panel.gui_k, "stiffness", float),
            (panel.gui_b, "damping", float),
            (panel.gui_mass, "particle_mass", float),
            (panel.gui_strength, "force_strength", float),
            (panel.gui_global_strength, "global_strength", float),
            (panel.gui_neighbours, "neighbours", int),
            (panel.gui_integrator, "integrator", str),
            (panel.gui_volume, "volume", bool),
        ):
            make = lambda v, n=name, c=convert: commands.SetParams({n: c(v)})  # noqa: E731
            panel.on(handle, send(make, name), what=name)
        from softbody_server.params import SCHEMA

        for name, handle in panel.gui_more.items():  # the schema-made controls
            p = SCHEMA[name]
            convert = {"float": float, "int": int, "bool": bool}.get(p.kind)
            if convert is None:  # a choice: the type of its choices
                convert = type(p.choices[0])
            make = lambda v, n=name, c=convert: commands.SetParams({n: c(v)})  # noqa: E731
            panel.on(handle, send(make, name), what=name)
        gravity = lambda v: commands.SetParams({"gravity": np.array([0.0, float(v), 0.0])})  # noqa: E731
        panel.on(panel.gui_gravity, send(gravity, "gravity"), what="gravity")
        panel.on(panel.gui_pause, send(commands.SetPaused, "pause"), what="pause")
        panel.on(panel.gui_step, send(lambda v: commands.StepOnce(), "step"), what="step")
        panel.on(panel.gui_reset, send(lambda v: commands.Reset(), "reset"), what="reset")

    # ------------------------------------------------------------------------ GUI actions
    def set_render_mode(self, mode: str, client=None) -> None:
        """``client``'s render mode (``None``: every browser's, and the default)."""
        if mode not in RENDER_MODES:
            raise UserError(f"render mode {mode!r}: choose one of {', '.join(RENDER_MODES)}")
        with self._lock:
            if client is None:
                self.render_mode = mode
            for view in self._views_of(client):
                view.mode = mode
                view.needs_rebuild = True
                self.panel.set_quietly(view.gui_mode, mode)
        self._update_outputs()
        self._refresh()

    def _set_show_mesh(self, show: bool, client=None) -> None:
        with self._lock:
            if client is None:
                self.show_mesh_with_lattice = bool(show)
            for view in self._views_of(client):
                view.mesh_with_lattice = bool(show)
                view.needs_rebuild = True
                self.panel.set_quietly(view.gui_show_mesh, bool(show))
        self._update_outputs()
        self._refresh()

    def set_texture(self, name_or_path, client=None) -> None:
        """``client``'s texture (``None``: every browser's, and the default)."""
        try:
            volume = self._load_texture(name_or_path)
        except UserError as exc:
            self._notify(client, "Texture rejected", str(exc))
            return
        self._use_texture(str(name_or_path), volume, client)

    def _use_texture(self, name: str, volume: np.ndarray, client) -> None:
        with self._lock:
            if client is None:
                self._volume, self.texture_name = volume, name
            for view in self._views_of(client):
                view.volume, view.texture_name = volume, name
                view.needs_rebuild = True
        self._refresh()

    def _set_repeat(self, repeat: float, client=None) -> None:
        with self._lock:
            if client is None:
                self.texture_repeat = float(repeat)
            for view in self._views_of(client):
                view.repeat = float(repeat)
                view.needs_rebuild = True
        self._refresh()

    def reload(self, source: str, client=None, *, upload: tuple | None = None):
        """Rebuild the body from ``source`` with the GUI's grid size and neighbourhood (and its
        live parameters). ``upload``: ``(name, path)`` when ``source`` is an uploaded file."""
        panel = self.panel
        grid = int(panel.value(self.gui_grid))
        neighbours = int(panel.value(self.gui_neighbours))
        live = self._gui_params()

        def build():
            sim = self.builder(source, resolution=grid, neighbours=neighbours)
            try:
                sim.set_params(**live)  # a reload keeps the live parameters
            except UserError as exc:
                log.info("reload: kept the new body's parameters (%s)", exc)
            return sim

        def done(f):
            if f.exception() is not None:
                if upload is not None:
                    uploads.discard(upload[1])
                return
            current = self._upload
            kept = upload[1] if upload is not None else None
            if current is not None and str(source) == str(current):
                kept = current  # Reload of the uploaded body: its file stays
            if current is not None and current != kept:
                uploads.discard(current)  # the previous upload's body is gone
            self._upload = kept
            self.source = str(source)
            self.built_resolution = grid
            panel.set_quietly(self.gui_integrator, str(self.loop.params["integrator"]))
            self._set_body_strength(client)  # the new body's default strength and range
            with self._lock:
                self.texture_cache.new_body()  # its own palettes
                for view in (self.shared_view, *self.views.values()):
                    view.needs_rebuild = True
            self._update_outputs()

        future = self.loop.send(commands.Reload(build))
        future.add_done_callback(done)
        name = upload[0] if upload is not None else Path(str(source)).name
        return self._report(future, client, f"loading {name}", upload=upload)

    def _gui_params(self) -> dict:
        value = self.panel.value
        return {
            "stiffness": float(value(self.gui_k)),
            "damping": float(value(self.gui_b)),
            "particle_mass": float(value(self.gui_mass)),
            "gravity": np.array([0.0, float(value(self.gui_gravity)), 0.0]),
            "force_strength": float(value(self.gui_strength)),
            "global_strength": float(value(self.gui_global_strength)),
            "integrator": str(value(self.gui_integrator)),
        }
