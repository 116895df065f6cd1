"""The browser viewer: a viser server showing the loop's frames, turning GUI input into commands.

Threads: the :class:`~softbody_server.server.loop.SimulationLoop` steps the physics; this module's
*streamer* thread waits for the newest frame and writes it into viser scene nodes inside
``server.atomic()`` (so a frame is applied at once); viser's own event loop serialises and sends
per client, coalescing updates of the same property, so a slow or vanished browser only receives
fewer frames and never slows the physics or the other browsers. GUI callbacks (viser's thread
pool) only submit commands.

How the mesh gets its volume-texture colours cheaply. viser 1.1's plain mesh node
(``add_mesh_simple``) has one colour and recomputes normals on the client; a GLB
(``add_mesh_trimesh``) has vertex colours but must be re-sent whole on every change. The colours
never change during a simulation (each vertex samples the texture at its *undeformed* position),
so the mesh is split once into :data:`PALETTE_SIZE` plain mesh nodes, one per palette colour
(k-means over the faces' sampled colours); each frame only the vertex positions of each part are
sent (12 bytes per vertex, plus the few vertices shared by two parts). Faces are therefore flat
per-face colours from a palette, not per-vertex gradients.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from softbody_server.errors import UserError
from softbody_server.params import gui_slider
from softbody_server.server.loop import Frame, SimulationLoop, Topology

log = logging.getLogger("softbody.server")

RENDER_MODES = ("mesh", "particles", "springs", "cubes")
TOOLS = ("push", "pull", "cut")
PALETTE_SIZE = 12
MAX_UPLOAD_BYTES = 20 * 1024 * 1024
MAX_UPLOAD_FACES = 300_000
CLICK_FORCE_SECONDS = 0.3
PULSE_SECONDS = 0.35
BODY_COLOUR = (200, 170, 140)

_OUTPUTS_FOR_MODE = {
    "mesh": {"positions", "mesh"},
    "particles": {"positions", "particle_stress"},
    "springs": {"positions", "spring_stress"},
    "cubes": {"positions", "particle_stress"},
}


# ----------------------------------------------------------------------------- pure helpers
def stress_colours(stress: np.ndarray) -> np.ndarray:
    """Black at rest to red under load: ``(N,) float`` (0 rest, 1 very red) -> ``(N, 3) uint8``."""
    out = np.zeros((len(stress), 3), np.uint8)
    out[:, 0] = np.clip(np.nan_to_num(stress) * 255.0, 0.0, 255.0).astype(np.uint8)
    return out


def pick_particles(
    positions: np.ndarray,
    alive: np.ndarray,
    origin,
    direction,
    *,
    hit_radius: float,
    radius: float,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Particles near the first hit of a ray, like the thesis's rectangle around the cursor.

    The first hit is, among the alive particles within ``hit_radius`` [m] of the ray, the one
    closest to the ray in the layer nearest the camera (half a ``hit_radius`` deep); the
    selection is every alive particle within ``radius`` [m] of it.

    Args:
        positions: ``(P, 3)`` particle positions [m].
        alive: ``(P,) bool``.
        origin, direction: the ray (world frame; direction need not be unit).
    Returns:
        ``(indices (n,) int64, hit point (3,) or None)``; empty when the ray misses.
    """
    d = np.asarray(direction, np.float64)
    norm = np.linalg.norm(d)
    if not np.isfinite(norm) or norm == 0:
        return np.zeros(0, np.int64), None
    d = d / norm
    rel = np.asarray(positions, np.float64) - np.asarray(origin, np.float64)
    t = rel @ d
    dist2 = np.einsum("ij,ij->i", rel, rel) - t * t
    ok = alive & (t > 0) & (dist2 <= hit_radius * hit_radius)
    if not ok.any():
        return np.zeros(0, np.int64), None
    candidates = np.flatnonzero(ok)
    # The nearest layer along the ray, then the particle in it closest to the ray.
    front = candidates[t[candidates] <= t[candidates].min() + 0.5 * hit_radius]
    first = front[np.argmin(dist2[front])]
    hit = np.asarray(positions[first], np.float64)
    near = alive & (np.sum((positions - hit) ** 2, axis=1) <= radius * radius)
    return np.flatnonzero(near), hit


def direction_from_angles(xz_deg: float, yz_deg: float) -> np.ndarray:
    """Unit force direction: ``xz_deg`` turns it in the XZ plane (0 = +x, 90 = +z), ``yz_deg``
    tilts it out of that plane in the YZ plane (+90 = straight up, -90 = straight down)."""
    a, b = math.radians(xz_deg), math.radians(yz_deg)
    return np.array([math.cos(b) * math.cos(a), math.sin(b), math.cos(b) * math.sin(a)])


@dataclasses.dataclass
class PaletteMesh:
    """A mesh split into one part per palette colour (see the module docstring).

    Attributes:
        palette: ``(K, 3) uint8`` part colours.
        vertex_ids: per part, the ``(n_k,) int64`` global vertex ids it uses.
        faces: per part, ``(f_k, 3) int32`` faces in part-local vertex ids.
    """

    palette: np.ndarray
    vertex_ids: list[np.ndarray]
    faces: list[np.ndarray]

    @property
    def sent_vertices(self) -> int:
        return int(sum(len(v) for v in self.vertex_ids))


def make_palette(
    vertex_colours: np.ndarray, faces: np.ndarray, k: int = PALETTE_SIZE
) -> np.ndarray:
    """``k`` representative colours ``(k', 3) uint8`` of the faces (a few k-means iterations)."""
    face_colours = vertex_colours[faces].astype(np.float32).mean(axis=1)
    unique = np.unique(np.rint(face_colours).astype(np.uint8), axis=0)
    if len(unique) <= k:
        return unique
    rng = np.random.default_rng(0)
    centres = unique[rng.choice(len(unique), k, replace=False)].astype(np.float32)
    sample = face_colours[rng.choice(len(face_colours), min(len(face_colours), 20000), False)]
    for _ in range(12):
        label = _nearest(sample, centres)
        for c in range(k):
            members = sample[label == c]
            if len(members):
                centres[c] = members.mean(axis=0)
    return np.clip(np.rint(centres), 0, 255).astype(np.uint8)


def _nearest(colours: np.ndarray, palette: np.ndarray) -> np.ndarray:
    d = ((colours[:, None, :] - palette[None, :, :].astype(np.float32)) ** 2).sum(axis=2)
    return np.argmin(d, axis=1)


def split_by_palette(
    vertex_colours: np.ndarray, faces: np.ndarray, palette: np.ndarray, *, smoothing: int = 2
) -> PaletteMesh:
    """Label faces with palette colours and build the per-colour parts.

    Every vertex takes its nearest palette colour; a face takes the label two of its vertices
    agree on (else its first vertex's); ``smoothing`` rounds of "a vertex takes the most common
    label of its faces" then straighten ragged borders. Border vertices are sent once per part
    that uses them, so fewer, smoother regions mean fewer bytes per frame.
    """
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    if len(faces) == 0:
        return PaletteMesh(palette=palette[:0], vertex_ids=[], faces=[])
    vertex_label = _nearest(vertex_colours.astype(np.float32), palette)
    label = _vote(vertex_label, faces)
    k = len(palette)
    for _ in range(smoothing):
        counts = np.zeros((len(vertex_colours), k), np.int32)
        for corner in range(3):
            np.add.at(counts, (faces[:, corner], label), 1)
        label = _vote(counts.argmax(axis=1), faces)
    ids, local, keep = [], [], []
    for c in range(k):
        f = faces[label == c]
        if len(f) == 0:
            continue
        used, inverse = np.unique(f, return_inverse=True)
        ids.append(used)
        local.append(inverse.reshape(-1, 3).astype(np.int32))
        keep.append(c)
    return PaletteMesh(palette=palette[keep], vertex_ids=ids, faces=local)


def _vote(vertex_label: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = (vertex_label[faces[:, i]] for i in range(3))
    return np.where(b == c, b, a)


def cube_instances(positions: np.ndarray, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centres ``(C, 3)`` and per-axis sizes ``(C, 3)`` of the (deformed) lattice cells [m]."""
    corners = positions[cells]  # (C, 8, 3); corner c = dx + 2 dy + 4 dz
    centres = corners.mean(axis=1)
    sizes = np.empty_like(centres)
    for axis, bit in enumerate((1, 2, 4)):
        lo = [c for c in range(8) if not c & bit]
        hi = [c | bit for c in lo]
        sizes[:, axis] = np.linalg.norm(corners[:, hi] - corners[:, lo], axis=2).mean(axis=1)
    return centres, sizes


_BOX_VERTICES = np.array(
    [[x, y, z] for z in (-0.5, 0.5) for y in (-0.5, 0.5) for x in (-0.5, 0.5)], np.float32
)
_BOX_FACES = np.array(
    [
        [0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6],  # -z, +z
        [0, 1, 4], [1, 5, 4], [2, 6, 3], [3, 6, 7],  # -y, +y
        [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5],  # -x, +x
    ],
    np.uint32,
)  # fmt: skip


@dataclasses.dataclass
class StreamStats:
    """What the streamer thread measured over its last window."""

    fps: float = 0.0
    cpu_ms: float = 0.0
    """Median CPU time of the streamer to apply one frame to the scene [ms]."""
    bytes_per_frame: float = 0.0
    """Array payload handed to viser per frame (what each client receives) [bytes]."""
    frames: int = 0
    clients: int = 0


def warm_up(simulator) -> float:
    """Compile the kernel variants a viewer switches to (a local push, a global force) and every
    output, then :meth:`reset` the simulator; returns the seconds spent.

    The physics compiles one kernel per combination of active force terms on first use; without
    this the first click would stall the simulation thread for as long as that compile takes.
    Call it before the loop starts (or on the simulation thread).
    """
    t0 = time.perf_counter()
    sim = simulator
    if sim.model.particle_count:
        sim.step()
        sim.set_local_force([0], [0.0, 0.0, 1e-9])
        sim.step()
        sim.set_global_force([1e-9, 0.0, 0.0])
        sim.step()
        sim.clear_local_force()
        sim.step()
        sim.set_global_force([0.0, 0.0, 0.0])
        sim.step()
        sim.mesh_vertices()
        sim.particle_stress()
        sim.spring_stress()
        sim.energy()
        sim.max_speed()
        sim.reset()
    return time.perf_counter() - t0


def resolve_source(source) -> tuple[str, str]:
    """``("scene", path)`` for a ``.toml`` file or a bundled scene name, else ``("mesh", source)``
    (a mesh path or bundled mesh name; the mesh loader reports what is wrong with it)."""
    from softbody_server.assets import bundled_meshes, bundled_scenes

    text = str(source)
    scenes = bundled_scenes()
    if text.lower().endswith(".toml"):
        if Path(text).is_file():
            return "scene", text
        if Path(text).stem in scenes:
            return "scene", str(scenes[Path(text).stem])
        raise UserError(
            f"{text}: no such scene file (bundled scenes: {', '.join(scenes) or 'none'})"
        )
    if text not in bundled_meshes() and not Path(text).is_file() and text in scenes:
        return "scene", str(scenes[text])
    return "mesh", text


def default_builder(source: str, **options):
    """Build a :class:`~softbody_server.physics.Simulator` from a mesh (path or bundled name)
    or a scene (``.toml`` path or bundled scene name; ``options`` then do not apply)."""
    from softbody_server.physics.simulator import Simulator

    kind, target = resolve_source(source)
    if kind == "scene":
        from softbody_server.scene import load_scene

        return Simulator(load_scene(target))
    options = {k: v for k, v in options.items() if v is not None}
    return Simulator.from_mesh(target, **options)


# ------------------------------------------------------------------------------------- app
class ViewerApp:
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

        from softbody_server.assets import bundled_meshes, bundled_textures

        if render_mode not in RENDER_MODES:
            raise UserError(f"render mode {render_mode!r}: choose one of {', '.join(RENDER_MODES)}")
        self.loop = loop
        self.builder = builder
        self.source = str(source)
        self.meshes = bundled_meshes()
        self.textures = bundled_textures()
        self.render_mode = render_mode
        self.show_mesh_with_lattice = True
        self.texture_repeat = float(texture_repeat)
        self.texture_name = texture
        self._volume = self._load_texture(texture)
        self._lock = threading.RLock()  # guards scene nodes + the fields below
        self._nodes: dict[str, object] = {}
        self._node_topology = -1
        self._palette: np.ndarray | None = None
        self._palette_mesh: PaletteMesh | None = None
        self._palette_topology: tuple | None = None
        self._needs_rebuild = True
        self._frame: Frame | None = None
        self._stop = threading.Event()
        self._click_token = 0
        self._pulses: dict[str, tuple[np.ndarray, float]] = {}
        self._pulse_timer: threading.Timer | None = None
        self.stream = StreamStats()
        self.events: list[str] = []  # notifications shown (tests read it)
        self.last_pick: tuple | None = None  # (tool, indices, hit, ray direction)
        self.drag_phases: list[str] = []

        self.server = viser.ViserServer(host=host, port=port, label="softbody", verbose=verbose)
        self.server.scene.set_up_direction("+y")
        sim = loop.simulator
        centre, extent = _bounds(sim)
        self.server.initial_camera.look_at = tuple(centre - [0.0, 0.1 * extent, 0.0])
        self.server.initial_camera.position = tuple(centre + [0.0, 0.5 * extent, 1.9 * extent])
        self.server.scene.add_grid(
            "/floor",
            width=4.0 * extent,
            height=4.0 * extent,
            plane="xz",
            cell_size=0.25 * extent,
            section_size=extent,
            position=(float(centre[0]), 0.0, float(centre[2])),
        )
        self._watchdog_seen = 0
        self._build_gui(sim, resolution)
        self.subscription = loop.subscribe(set())
        self.server.scene.on_click()(self._on_scene_click)
        self.server.on_client_connect(lambda client: self._update_outputs())
        self.server.on_client_disconnect(lambda client: self._update_outputs())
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

    # --------------------------------------------------------------------------- helpers
    def _load_texture(self, name_or_path) -> np.ndarray:
        from softbody_server.textures import load_texture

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
                pass

    def _report(self, future, client, what: str) -> None:
        """Show a command's UserError to the client that asked for it."""

        def done(f):
            exc = f.exception()
            if exc is None:
                return
            if isinstance(exc, UserError):
                self._notify(client, f"{what} rejected", str(exc))
            else:
                self._notify(client, f"{what} failed", f"{type(exc).__name__}: {exc}")

        future.add_done_callback(done)
        return future

    def _wanted_outputs(self) -> set[str]:
        if not self.server.get_clients():
            return set()
        wanted = set(_OUTPUTS_FOR_MODE[self.render_mode])
        topo = self.loop.topology
        if topo is not None and len(topo.faces) == 0:
            wanted |= _OUTPUTS_FOR_MODE["cubes"]  # no mesh: mesh mode shows the cubes
        if self.render_mode != "mesh" and self.show_mesh_with_lattice:
            wanted.add("mesh")
        wanted.add("energy")
        return wanted

    def _update_outputs(self) -> None:
        self.subscription.outputs = self._wanted_outputs()
        with self._lock:
            self._needs_rebuild = True

    # ------------------------------------------------------------------------------- GUI
    def _build_gui(self, sim, resolution: int) -> None:
        gui = self.server.gui
        p = sim.params
        with gui.add_folder("Model"):
            from softbody_server.assets import bundled_scenes

            names = list(self.meshes) + [f"{n}.toml" for n in bundled_scenes()]
            if self.source not in names:
                names.insert(0, self.source)
            self.gui_model = gui.add_dropdown("Mesh / scene", names, initial_value=self.source)
            self.gui_upload = gui.add_upload_button("Upload mesh")
            self.gui_grid = gui.add_slider(
                "Grid size [cells]",
                **gui_slider("resolution", int(resolution)),
                hint="cells along the longest side; applied by Reload model",
            )
            self.gui_reload = gui.add_button("Reload model")
        with gui.add_folder("Texture"):
            tex = list(self.textures) or [self.texture_name]
            self.gui_texture = gui.add_dropdown(
                "Volume",
                tex,
                initial_value=self.texture_name if self.texture_name in tex else tex[0],
            )
            self.gui_texture_upload = gui.add_upload_button("Load .npy volume")
            self.gui_repeat = gui.add_slider(
                "Repeat", min=0.5, max=8.0, step=0.5, initial_value=self.texture_repeat
            )
        with gui.add_folder("View"):
            self.gui_mode = gui.add_dropdown(
                "Render mode", RENDER_MODES, initial_value=self.render_mode
            )
            self.gui_show_mesh = gui.add_checkbox("Mesh with lattice", initial_value=True)
        with gui.add_folder("Physics"):
            self.gui_neighbours = gui.add_dropdown(
                "Neighbourhood", ("6", "18", "26"), initial_value=str(int(p.neighbours))
            )
            # ranges from the parameter schema; they always contain the current value
            self.gui_k = gui.add_slider("Stiffness k [N/m]", **gui_slider("stiffness", p.stiffness))
            self.gui_b = gui.add_slider("Damping b [N s/m]", **gui_slider("damping", p.damping))
            self.gui_mass = gui.add_slider(
                "Particle mass [kg]", **gui_slider("particle_mass", p.particle_mass)
            )
            self.gui_gravity = gui.add_slider(
                "Gravity y [m/s²]", **gui_slider("gravity", float(np.asarray(p.gravity)[1]))
            )
            self.gui_strength = gui.add_slider(
                "Force strength [N]", **gui_slider("force_strength", p.force_strength)
            )
            integrators = tuple(_integrator_names(sim))
            self.gui_integrator = gui.add_dropdown(
                "Integrator", integrators, initial_value=str(p.integrator)
            )
            self.gui_pause = gui.add_checkbox("Pause", initial_value=bool(sim.paused))
            self.gui_step = gui.add_button("Single step")
            self.gui_reset = gui.add_button("Reset")
        with gui.add_folder("Interaction"):
            self.gui_tool = gui.add_dropdown("Click tool", TOOLS, initial_value="push")
            self.gui_radius = gui.add_slider(
                "Pick radius [m]", min=0.01, max=0.5, step=0.01, initial_value=0.08
            )
        with gui.add_folder("External force"):
            self.gui_xz = gui.add_slider("Direction in XZ [°]", min=-180, max=180, step=5,
                                         initial_value=0)  # fmt: skip
            self.gui_yz = gui.add_slider("Direction in YZ [°]", min=-90, max=90, step=5,
                                         initial_value=0)  # fmt: skip
            self.gui_global = gui.add_checkbox("Apply global force (toggle)", initial_value=False)
            self.gui_pulse = gui.add_button("Apply global force (hold: G)")
            self.gui_press = gui.add_button("Press down (hold: X)")
            self.gui_lift = gui.add_button("Lift up (hold: Y)")
        with gui.add_folder("Stats"):
            self.gui_stats = gui.add_markdown("starting…")
            x = np.zeros(2)
            self.gui_plot = gui.add_uplot(
                data=(x, x, x),
                series=(
                    {"label": "sim time [s]"},
                    {"label": "step [ms]", "stroke": "blue", "scale": "ms"},
                    {"label": "energy [J]", "stroke": "red", "scale": "J"},
                ),
                scales={"x": {"time": False}, "ms": {"auto": True}, "J": {"auto": True}},
                axes=({}, {"scale": "ms"}, {"scale": "J", "side": 1}),
                title="step time and energy",
                aspect=1.6,
            )

        for cmd, key in (("global", "G"), ("press", "X"), ("lift", "Y")):
            handle = gui.add_command(f"Force: {cmd}", hotkey=key)
            handle.on_trigger(lambda event, cmd=cmd: self._pulse(cmd))
        self.gui_pulse.on_click(lambda event: self._pulse("global"))
        self.gui_press.on_click(lambda event: self._pulse("press"))
        self.gui_lift.on_click(lambda event: self._pulse("lift"))
        self.gui_global.on_update(lambda event: self._apply_global_force(event.client))
        self.gui_xz.on_update(lambda event: self._apply_global_force(event.client))
        self.gui_yz.on_update(lambda event: self._apply_global_force(event.client))

        def param(handle, name, convert=float):
            def cb(event):
                self._report(
                    self.loop.set_params(**{name: convert(handle.value)}), event.client, name
                )

            handle.on_update(cb)

        param(self.gui_k, "stiffness")
        param(self.gui_b, "damping")
        param(self.gui_mass, "particle_mass")
        param(self.gui_strength, "force_strength")
        param(self.gui_neighbours, "neighbours", int)
        param(self.gui_integrator, "integrator", str)
        self.gui_gravity.on_update(
            lambda event: self._report(
                self.loop.set_params(gravity=np.array([0.0, float(self.gui_gravity.value), 0.0])),
                event.client,
                "gravity",
            )
        )
        self.gui_pause.on_update(
            lambda event: self._report(
                self.loop.set_paused(self.gui_pause.value), event.client, "pause"
            )
        )
        self.gui_step.on_click(
            lambda event: self._report(self.loop.step_once(), event.client, "step")
        )
        self.gui_reset.on_click(
            lambda event: self._report(self.loop.reset(), event.client, "reset")
        )
        self.gui_reload.on_click(lambda event: self.reload(self.source, event.client))
        self.gui_model.on_update(lambda event: self.reload(self.gui_model.value, event.client))
        self.gui_upload.on_upload(lambda event: self._on_mesh_upload(event))
        self.gui_texture.on_update(
            lambda event: self.set_texture(self.gui_texture.value, event.client)
        )
        self.gui_texture_upload.on_upload(lambda event: self._on_texture_upload(event))
        self.gui_repeat.on_update(lambda event: self._set_repeat(self.gui_repeat.value))
        self.gui_mode.on_update(lambda event: self.set_render_mode(self.gui_mode.value))
        self.gui_show_mesh.on_update(lambda event: self._set_show_mesh(self.gui_show_mesh.value))

    # ---------------------------------------------------------------------- GUI actions
    def set_render_mode(self, mode: str) -> None:
        if mode not in RENDER_MODES:
            raise UserError(f"render mode {mode!r}: choose one of {', '.join(RENDER_MODES)}")
        with self._lock:
            self.render_mode = mode
        if self.gui_mode.value != mode:
            self.gui_mode.value = mode  # other browsers (and a server-side call) see it too
        self._update_outputs()
        self.loop.submit(lambda sim: None)  # wake the stream if the body was at rest

    def _set_show_mesh(self, show: bool) -> None:
        with self._lock:
            self.show_mesh_with_lattice = bool(show)
        self._update_outputs()
        self.loop.submit(lambda sim: None)

    def set_texture(self, name_or_path, client=None) -> None:
        try:
            volume = self._load_texture(name_or_path)
        except UserError as exc:
            self._notify(client, "Texture rejected", str(exc))
            return
        with self._lock:
            self._volume = volume
            self.texture_name = str(name_or_path)
            self._palette = None
            self._needs_rebuild = True
        self.loop.submit(lambda sim: None)

    def _set_repeat(self, repeat: float) -> None:
        with self._lock:
            self.texture_repeat = float(repeat)
            self._palette = None
            self._needs_rebuild = True
        self.loop.submit(lambda sim: None)

    def reload(self, source: str, client=None, **options):
        """Rebuild the body from ``source`` with the GUI's grid size and neighbourhood."""
        grid = int(self.gui_grid.value)
        neighbours = int(self.gui_neighbours.value)

        live = self._gui_params()

        def build():
            sim = self.builder(source, resolution=grid, neighbours=neighbours, **options)
            try:
                sim.set_params(**live)  # a reload keeps the live parameters
            except UserError as exc:
                log.info("reload: kept the new body's parameters (%s)", exc)
            return sim

        def done(f):
            if f.exception() is None:
                self.source = str(source)
                self._push_params_to_gui(f.result())
                with self._lock:
                    self._palette = None
                    self._needs_rebuild = True
                self._update_outputs()

        future = self.loop.replace_simulator(build)
        future.add_done_callback(done)
        return self._report(future, client, f"loading {Path(str(source)).name}")

    def _gui_params(self) -> dict:
        return {
            "stiffness": float(self.gui_k.value),
            "damping": float(self.gui_b.value),
            "particle_mass": float(self.gui_mass.value),
            "gravity": np.array([0.0, float(self.gui_gravity.value), 0.0]),
            "force_strength": float(self.gui_strength.value),
            "integrator": str(self.gui_integrator.value),
        }

    def _push_params_to_gui(self, sim) -> None:
        p = sim.params
        try:
            self.gui_pause.value = bool(sim.paused)
            self.gui_integrator.value = str(p.integrator)
        except Exception:
            pass

    def _on_mesh_upload(self, event) -> None:
        from softbody_server.assets import MESH_SUFFIXES

        upload = event.target.value
        client = event.client
        try:
            suffix = Path(upload.name).suffix.lower()
            if suffix not in MESH_SUFFIXES:
                raise UserError(
                    f"{upload.name}: unsupported mesh type (use {', '.join(MESH_SUFFIXES)})"
                )
            if len(upload.content) > MAX_UPLOAD_BYTES:
                raise UserError(
                    f"{upload.name}: {len(upload.content) / 1e6:.1f} MB exceeds the "
                    f"{MAX_UPLOAD_BYTES / 1e6:.0f} MB upload limit"
                )
            folder = Path(tempfile.mkdtemp(prefix="softbody-upload-"))
            path = folder / Path(upload.name).name
            path.write_bytes(upload.content)
            self._check_mesh_file(path, upload.name)
        except UserError as exc:
            self._notify(client, "Upload rejected", str(exc))
            return
        self.reload(str(path), client)

    @staticmethod
    def _check_mesh_file(path: Path, label: str) -> None:
        """Parse the upload once here so a bad file never reaches the simulation thread."""
        from softbody_server.geometry.mesh import load_mesh

        mesh = load_mesh(path)
        if len(mesh.faces) > MAX_UPLOAD_FACES:
            raise UserError(
                f"{label}: {len(mesh.faces)} faces exceeds the {MAX_UPLOAD_FACES} face limit"
            )

    def _on_texture_upload(self, event) -> None:
        upload = event.target.value
        if not upload.name.lower().endswith(".npy"):
            self._notify(event.client, "Texture rejected", f"{upload.name}: expected a .npy file")
            return
        if len(upload.content) > MAX_UPLOAD_BYTES:
            self._notify(event.client, "Texture rejected", f"{upload.name}: file too large")
            return
        folder = Path(tempfile.mkdtemp(prefix="softbody-texture-"))
        path = folder / Path(upload.name).name
        path.write_bytes(upload.content)
        self.set_texture(path, event.client)

    # ---------------------------------------------------------------------- forces, picking
    def _force_strength(self) -> float:
        return float(self.gui_strength.value)

    def _total_global_force(self) -> np.ndarray:
        now = time.monotonic()
        total = np.zeros(3)
        if self.gui_global.value:
            total += self._force_strength() * direction_from_angles(
                self.gui_xz.value, self.gui_yz.value
            )
        for vec, until in self._pulses.values():
            if until > now:
                total += vec
        return total

    def _apply_global_force(self, client=None) -> None:
        self._report(self.loop.set_global_force(self._total_global_force()), client, "force")

    def _pulse(self, kind: str) -> None:
        """A force that lasts :data:`PULSE_SECONDS`; key repeat keeps extending it (≈ hold)."""
        s = self._force_strength()
        if kind == "global":
            vec = s * direction_from_angles(self.gui_xz.value, self.gui_yz.value)
        elif kind == "press":
            vec = np.array([0.0, -s, 0.0])
        else:
            vec = np.array([0.0, s, 0.0])
        with self._lock:
            self._pulses[kind] = (vec, time.monotonic() + PULSE_SECONDS)
            if self._pulse_timer is not None:
                self._pulse_timer.cancel()
            self._pulse_timer = threading.Timer(PULSE_SECONDS + 0.02, self._expire_pulses)
            self._pulse_timer.daemon = True
            self._pulse_timer.start()
        self._apply_global_force()

    def _expire_pulses(self) -> None:
        now = time.monotonic()
        with self._lock:
            self._pulses = {k: v for k, v in self._pulses.items() if v[1] > now}
        self._apply_global_force()

    def _latest_positions(self) -> tuple[np.ndarray, np.ndarray] | None:
        frame = self._frame or self.subscription.latest()
        if frame is None or frame.positions is None:
            return None
        return frame.positions, frame.topology.alive

    def _hit_radius(self) -> float:
        topo = self.loop.topology
        cell = topo.cell_size if topo is not None and topo.cell_size > 0 else 0.05
        return max(cell, 1e-3)

    def pick(self, origin, direction) -> tuple[np.ndarray, np.ndarray | None]:
        """Particles a ray selects (first hit + the GUI's pick radius)."""
        latest = self._latest_positions()
        if latest is None:
            return np.zeros(0, np.int64), None
        positions, alive = latest
        return pick_particles(
            positions,
            alive,
            origin,
            direction,
            hit_radius=self._hit_radius(),
            radius=float(self.gui_radius.value),
        )

    def apply_ray(self, origin, direction, *, tool: str | None = None, client=None, hold=None):
        """What a click does: push/pull the particles under the ray, or cut them.

        ``hold`` [s]: how long the push lasts (``None``: :data:`CLICK_FORCE_SECONDS`;
        ``math.inf``: until :meth:`release`). Returns the selected particle indices.
        """
        indices, hit = self.pick(origin, direction)
        return self._apply(indices, hit, direction, tool=tool, client=client, hold=hold)

    def apply_at(self, point, direction, *, tool: str | None = None, client=None, hold=None):
        """Like :meth:`apply_ray` for a known surface point (a drag's grab point): the particles
        within the pick radius of the alive particle nearest to ``point`` (if within 2 cells)."""
        latest = self._latest_positions()
        indices, hit = np.zeros(0, np.int64), None
        if latest is not None:
            positions, alive = latest
            live = np.flatnonzero(alive)
            if len(live):
                d2 = np.sum((positions[live] - np.asarray(point, np.float32)) ** 2, axis=1)
                nearest = live[np.argmin(d2)]
                if d2.min() <= (2 * self._hit_radius()) ** 2:
                    hit = np.asarray(positions[nearest], np.float64)
                    r = float(self.gui_radius.value)
                    near = alive & (np.sum((positions - hit) ** 2, axis=1) <= r * r)
                    indices = np.flatnonzero(near)
        return self._apply(indices, hit, direction, tool=tool, client=client, hold=hold)

    def _apply(self, indices, hit, direction, *, tool, client, hold):
        tool = tool or self.gui_tool.value
        self.last_pick = (tool, indices, hit, np.asarray(direction, np.float64))
        if hit is None or len(indices) == 0:
            return indices
        if tool == "cut":
            self._report(self.loop.cut(indices), client, "cut")
            return indices
        d = np.asarray(direction, np.float64)
        d = d / np.linalg.norm(d)
        sign = 1.0 if tool == "push" else -1.0
        self._click_token += 1
        token = self._click_token
        self._report(
            self.loop.set_local_force(indices, sign * self._force_strength() * d), client, tool
        )
        duration = CLICK_FORCE_SECONDS if hold is None else hold
        if math.isfinite(duration):
            timer = threading.Timer(duration, self._release_if, args=(token,))
            timer.daemon = True
            timer.start()
        return indices

    def _release_if(self, token: int) -> None:
        if token == self._click_token:
            self.loop.clear_local_force()

    def release(self) -> None:
        """End a held push/pull."""
        self._click_token += 1
        self.loop.clear_local_force()

    def _on_scene_click(self, event) -> None:
        if event.ray_origin is None or event.ray_direction is None:
            return
        self.apply_ray(event.ray_origin, event.ray_direction, client=event.client)

    def _on_node_drag(self, event) -> None:
        """Drag on the body: push/pull along the view ray through the grab point while it lasts."""
        self.drag_phases.append(event.phase)
        if event.phase == "end":
            self.release()
            return
        if event.phase != "start":
            return
        tool = self.gui_tool.value
        if tool == "cut":
            return
        try:
            eye = np.asarray(event.client.camera.position, np.float64)
        except Exception:
            return
        hit = np.asarray(event.start_position, np.float64)
        self.apply_at(hit, hit - eye, tool=tool, client=event.client, hold=math.inf)

    # ------------------------------------------------------------------------ streaming
    def _stream(self) -> None:
        window_start = time.perf_counter()
        frames = 0
        cpu: list[float] = []
        payload: list[int] = []
        last_gui = 0.0
        while not self._stop.is_set():
            frame = self.subscription.wait(timeout=0.25)
            now = time.perf_counter()
            if frame is not None:
                self._frame = frame
                if self.server.get_clients():
                    c0 = time.thread_time()
                    try:
                        nbytes = self._apply_frame(frame)
                    except Exception:
                        log.exception("could not apply a frame to the viser scene")
                        nbytes = 0
                    cpu.append(1e3 * (time.thread_time() - c0))
                    payload.append(nbytes)
                    frames += 1
            if now - last_gui >= 0.5:
                span = now - window_start
                self.stream = StreamStats(
                    fps=frames / span if span > 0 else 0.0,
                    cpu_ms=float(np.median(cpu)) if cpu else 0.0,
                    bytes_per_frame=float(np.median(payload)) if payload else 0.0,
                    frames=self.stream.frames + frames,
                    clients=len(self.server.get_clients()),
                )
                window_start, frames, cpu, payload = now, 0, [], []
                last_gui = now
                try:
                    self._update_stats_gui()
                except Exception:
                    log.exception("could not update the stats panel")

    def _update_stats_gui(self) -> None:
        s = self.loop.stats
        st = self.stream
        events = list(getattr(self.loop.simulator, "events", ()))
        if len(events) < self._watchdog_seen:
            self._watchdog_seen = 0  # a reset or reload cleared them
        for event in events[self._watchdog_seen :]:
            self._notify(None, "Watchdog", f"{event} (simulation paused; press Reset)")
        self._watchdog_seen = len(events)
        if bool(self.gui_pause.value) != s.paused:
            self.gui_pause.value = s.paused
        self.gui_stats.content = (
            f"| | |\n|---|---|\n"
            f"| particles / springs / vertices | {s.particles} / {s.springs} / {s.vertices} |\n"
            f"| step time | {s.step_ms:.2f} ms (max {s.step_ms_max:.2f}) |\n"
            f"| physics rate | {s.physics_hz:.1f} / {s.target_hz:.0f} Hz |\n"
            f"| missed deadlines | {s.missed_deadlines} ({100 * s.missed_fraction:.2f} % overall, "
            f"{100 * s.missed_recent:.1f} % now) |\n"
            f"| stream | {st.fps:.1f} fps, {st.bytes_per_frame / 1024:.0f} KiB/frame, "
            f"{st.cpu_ms:.2f} ms CPU |\n"
            f"| real-time factor | {s.real_time_factor:.2f} |\n"
            f"| watchdog events | {s.watchdog_events} |\n"
            f"| clients | {st.clients}{' (at rest)' if s.at_rest else ''} |\n"
        )
        history = self.loop.history()[-300:]
        if len(history) >= 2:
            h = np.asarray(history, np.float64)
            energy = h[:, 2]
            mask = np.isfinite(energy)
            if mask.sum() >= 2:
                h = h[mask]
                self.gui_plot.data = (h[:, 0], h[:, 1], h[:, 2])

    def _apply_frame(self, frame: Frame) -> int:
        """Write one frame into the scene (atomically); returns the array bytes handed over."""
        with self._lock:
            topo = frame.topology
            if self._needs_rebuild or self._node_topology != topo.version:
                self._rebuild(frame)
                return sum(
                    getattr(a, "nbytes", 0)
                    for a in (frame.positions, frame.mesh_vertices, frame.particle_stress)
                )
            nbytes = 0
            with self.server.atomic():
                nbytes += self._update_nodes(frame)
            return nbytes

    def _mesh_parts(self, topo: Topology) -> PaletteMesh:
        if self._palette is None:
            colours = self._vertex_colours(topo)
            self._palette = make_palette(colours, topo.faces)
        if self._palette_mesh is None or self._palette_topology != (
            topo.version,
            id(self._palette),
        ):
            self._palette_mesh = split_by_palette(
                self._vertex_colours(topo), topo.faces, self._palette
            )
            self._palette_topology = (topo.version, id(self._palette))
        return self._palette_mesh

    def _vertex_colours(self, topo: Topology) -> np.ndarray:
        from softbody_server.textures import sample_trilinear

        key = (topo.version, self.texture_name, self.texture_repeat, id(self._volume))
        if getattr(self, "_colour_key", None) != key:
            self._colours = sample_trilinear(self._volume, topo.rest_vertices * self.texture_repeat)
            self._colour_key = key
        return self._colours

    def _rebuild(self, frame: Frame) -> None:
        """(Re)create the scene nodes the current render mode needs."""
        scene = self.server.scene
        topo = frame.topology
        for handle in self._nodes.values():
            try:
                handle.remove()
            except Exception:
                pass
        self._nodes = {}
        self._palette_mesh = None
        mode = self._effective_mode(topo)
        show_mesh = mode == "mesh" or self.show_mesh_with_lattice
        with self.server.atomic():
            if show_mesh and frame.mesh_vertices is not None and len(topo.faces):
                parts = self._mesh_parts(topo)
                opacity = None if mode == "mesh" else 0.35
                for i, (ids, faces) in enumerate(zip(parts.vertex_ids, parts.faces, strict=True)):
                    handle = scene.add_mesh_simple(
                        f"/body/mesh/{i}",
                        frame.mesh_vertices[ids],
                        faces,
                        color=tuple(int(c) for c in parts.palette[i]),
                        opacity=opacity,
                        flat_shading=False,
                        cast_shadow=False,
                        receive_shadow=False,
                    )
                    handle.on_drag(self._on_node_drag)
                    self._nodes[f"mesh{i}"] = handle
            alive = topo.alive
            if mode == "particles" and frame.positions is not None:
                self._nodes["particles"] = scene.add_point_cloud(
                    "/body/particles",
                    frame.positions[alive],
                    stress_colours(frame.particle_stress[alive]),
                    point_size=max(topo.cell_size * 0.25, 0.004),
                    point_shape="circle",
                    precision="float32",
                )
            elif mode == "springs" and frame.positions is not None:
                points = frame.positions[topo.springs]
                colours = np.repeat(stress_colours(frame.spring_stress)[:, None, :], 2, axis=1)
                self._nodes["springs"] = scene.add_line_segments(
                    "/body/springs", points, colours, thickness=1.5, thickness_units="screen"
                )
            elif mode == "cubes" and frame.positions is not None and len(topo.cells):
                centres, sizes = cube_instances(frame.positions, topo.cells)
                cell_stress = frame.particle_stress[topo.cells].mean(axis=1)
                handle = scene.add_batched_meshes_simple(
                    "/body/cubes",
                    _BOX_VERTICES,
                    _BOX_FACES,
                    batched_wxyzs=np.tile([1.0, 0.0, 0.0, 0.0], (len(centres), 1)),
                    batched_positions=centres,
                    batched_scales=0.85 * sizes,
                    batched_colors=stress_colours(cell_stress),
                    lod="off",
                    cast_shadow=False,
                    receive_shadow=False,
                )
                handle.on_drag(self._on_node_drag)
                self._nodes["cubes"] = handle
        self._node_topology = topo.version
        self._needs_rebuild = False

    def _effective_mode(self, topo: Topology) -> str:
        """The render mode, except that a body without a mesh shows its cubes in mesh mode."""
        if self.render_mode == "mesh" and len(topo.faces) == 0:
            return "cubes"
        return self.render_mode

    def _update_nodes(self, frame: Frame) -> int:
        topo = frame.topology
        nbytes = 0
        mode = self._effective_mode(topo)
        if self._palette_mesh is not None and frame.mesh_vertices is not None:
            for i, ids in enumerate(self._palette_mesh.vertex_ids):
                handle = self._nodes.get(f"mesh{i}")
                if handle is not None:
                    v = frame.mesh_vertices[ids]
                    handle.vertices = v
                    nbytes += v.nbytes
        alive = topo.alive
        if mode == "particles" and "particles" in self._nodes and frame.positions is not None:
            node = self._nodes["particles"]
            points = frame.positions[alive]
            colours = stress_colours(frame.particle_stress[alive])
            node.points = points
            node.colors = colours
            nbytes += points.nbytes + colours.nbytes
        elif mode == "springs" and "springs" in self._nodes and frame.spring_stress is not None:
            node = self._nodes["springs"]
            points = frame.positions[topo.springs]
            colours = np.repeat(stress_colours(frame.spring_stress)[:, None, :], 2, axis=1)
            node.points = points
            node.colors = colours
            nbytes += points.nbytes + colours.nbytes
        elif mode == "cubes" and "cubes" in self._nodes and frame.particle_stress is not None:
            node = self._nodes["cubes"]
            centres, sizes = cube_instances(frame.positions, topo.cells)
            colours = stress_colours(frame.particle_stress[topo.cells].mean(axis=1))
            node.batched_positions = centres
            node.batched_scales = 0.85 * sizes
            node.batched_colors = colours
            nbytes += centres.nbytes // 2 + sizes.nbytes // 2 + colours.nbytes
        return nbytes

    def node_names(self) -> list[str]:
        """Names of the body's scene nodes currently shown."""
        with self._lock:
            return [h.name for h in self._nodes.values()]


def _bounds(sim) -> tuple[np.ndarray, float]:
    """Centre (3,) and largest side [m] of the body's rest shape (for the initial camera)."""
    rest = np.asarray(sim.model.rest_positions, np.float64)
    if len(rest) == 0:
        return np.array([0.5, 0.5, 0.5]), 1.0
    lo, hi = rest.min(axis=0), rest.max(axis=0)
    return (lo + hi) / 2, float(max((hi - lo).max(), 0.1))


def _integrator_names(sim) -> list[str]:
    names = None
    try:
        from softbody_server.physics import simulator as simulator_module

        names = getattr(simulator_module, "INTEGRATORS", None)
    except ImportError:
        pass
    names = list(names) if names else []
    current = str(sim.params.integrator)
    if current not in names:
        names.insert(0, current)
    return names
