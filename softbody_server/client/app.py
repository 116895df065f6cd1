"""The client window: glfw events → commands, the latest frame → the renderer.

Keys (the thesis's, plus a few):

======================  ==============================================================
F / G (held)            push / pull the particles under the cursor along the view direction
H                       cut the particles under the cursor out of the body
X / Y (held)            press vertically: global force down / up
arrows                  turn the global force direction (left/right: in the XZ plane,
                        up/down: in the YZ plane); E switches that global force on/off
+ / -                   push strength ×1.25 / ÷1.25 [N per particle]
, / .                   global force strength (X / Y, E) ÷1.25 / ×1.25 [N per particle]
W / S, A / D            camera forwards / backwards, left / right; mouse drag orbits, scroll zooms
right-drag              grab the particles under the cursor and drag them (a damped spring to
                        the point under the cursor, at the grabbed depth); released on mouse-up
1 2 3 4                 render mode: particles, cubes, springs, mesh
K / L                   spring stiffness ÷1.25 / ×1.25 (a live parameter change)
N                       spring neighbourhood 6 → 18 → 26 → 6
V                       inversion recovery (the volume term) on / off
T                       next volume texture (none, checker, marble, wood)
P                       per-pixel Phong shader on/off (mesh mode)
[ / ]                   picking rectangle smaller / larger
R                       reload the body
space                   pause / resume (local mode)
Esc / Q                 quit
======================  ==============================================================

Stats (frames per second, draw time, particles, simulated time, latency) go to the window title.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import softbody_server.client  # noqa: F401 - sets the GL platform before glfw/OpenGL load
from softbody_server.client.mouse import MouseTools
from softbody_server.errors import UserError

TEXTURE_CYCLE = ("none", "checker", "marble", "wood")
MODE_KEYS = {"1": "particles", "2": "cubes", "3": "springs", "4": "mesh"}


def _glfw():
    import glfw

    return glfw


@dataclass
class Controls:
    """What the user has set with keys: push strength [N per particle: the server's shared
    ``force_strength`` once known, see :meth:`ClientApp.set_strength`], global force strength
    [N per particle: the shared ``global_strength``], global force direction (unit), whether it
    is on, the picking rectangle [pixels]."""

    strength: float = 2.0
    global_strength: float = 0.15
    global_direction: np.ndarray = field(default_factory=lambda: np.array([0.0, -1.0, 0.0]))
    global_on: bool = False
    pick_size: float = 16.0
    angle_xz: float = 0.0  # rotation of the global force direction about y [rad]
    angle_yz: float = 0.0  # rotation about x [rad]


class ClientApp(MouseTools):
    """One window showing one :class:`~softbody_server.client.sources.Source`.

    ``run(frames=N)`` draws ``N`` frames then returns; :meth:`screenshot` reads the last one.
    The glfw callbacks (:meth:`on_key`, :meth:`on_cursor`, ...) are plain methods, so a test
    can feed the same events a user would.
    """

    def __init__(
        self,
        source,
        *,
        mode: str = "mesh",
        texture: str = "marble",
        width: int = 1024,
        height: int = 768,
        visible: bool = True,
        vsync: bool = False,
        title: str = "softbody",
        panel: bool = False,
    ) -> None:
        from softbody_server.client.renderer import MODES

        if mode not in MODES:
            raise UserError(f"unknown render mode {mode!r} (choose from {', '.join(MODES)})")
        glfw = _glfw()
        if not glfw.init():
            raise UserError(
                "cannot open a window: GLFW failed to initialise (is DISPLAY set? "
                "run under Xvfb for headless use)"
            )
        # compatibility profile: no version or profile hints (llvmpipe gives 4.5 compat)
        glfw.window_hint(glfw.VISIBLE, glfw.TRUE if visible else glfw.FALSE)
        glfw.window_hint(glfw.DEPTH_BITS, 24)
        self.window = glfw.create_window(width, height, title, None, None)
        if not self.window:
            glfw.terminate()
            raise UserError("cannot open an OpenGL window (no usable GL driver?)")
        glfw.make_context_current(self.window)
        glfw.swap_interval(1 if vsync else 0)
        from softbody_server.client.camera import Camera
        from softbody_server.client.renderer import Renderer

        self.source = source
        self.renderer = Renderer()
        self.camera = Camera()
        self.controls = Controls()
        self.mode = mode
        self.title = title
        self.cursor = (width / 2.0, height / 2.0)
        self.held: set[str] = set()
        self.drag_from: tuple[float, float] | None = None
        self.picked = np.zeros(0, np.int32)
        self.grabbed: tuple[np.ndarray, float] | None = None  # (indices, depth [m]) while held
        self.frame_count = 0
        self.draw_ms: list[float] = []
        self.last_notice = ""
        self._topology_version = None
        self._framed = False
        self._last_title = 0.0
        self._textures: dict[str, np.ndarray | None] = {"none": None}
        self._shared_strength: dict[str, float] = {}
        self._follow_strength()
        self.set_texture(texture)
        glfw.set_key_callback(self.window, self.on_key)
        glfw.set_cursor_pos_callback(self.window, self.on_cursor)
        glfw.set_mouse_button_callback(self.window, self.on_mouse_button)
        glfw.set_scroll_callback(self.window, self.on_scroll)
        #: the Dear ImGui panel beside the view (client/panel.py); it forwards the callbacks
        self.panel = None
        if panel:
            from softbody_server.client.panel import Panel

            self.panel = Panel(self)
        self.source.subscribe(outputs=self.outputs())

    # ------------------------------------------------------------------------------ state
    def outputs(self) -> tuple[str, ...]:
        """What frames must carry for the current mode."""
        extra = {
            "particles": ("particle_stress",),
            "cubes": ("particle_stress",),
            "springs": ("spring_stress",),
            "mesh": ("mesh",),
        }[self.mode]
        return ("positions", *extra)

    def set_mode(self, mode: str) -> None:
        if mode != self.mode:
            self.mode = mode
            self.source.subscribe(outputs=self.outputs())

    def set_texture(self, name: str) -> None:
        """Switch the mesh's volume texture at run time (a bundled name, ``none`` or a
        ``.npy`` path)."""
        if name not in self._textures:
            from softbody_server.textures import load_texture

            self._textures[name] = load_texture(name)
        self.renderer.set_texture(name, self._textures[name])

    @property
    def size(self) -> tuple[int, int]:
        """Framebuffer size [pixels] (differs from the window size on HiDPI screens)."""
        return tuple(_glfw().get_framebuffer_size(self.window))

    @property
    def view_size(self) -> tuple[int, int]:
        """Framebuffer pixels of the 3D view: the window less the panel (at the right)."""
        w, h = self.size
        return (self.panel.view_width(w) if self.panel is not None else w), h

    def update_global_force(self) -> None:
        c = self.controls
        if "x" in self.held or "y" in self.held:
            d = np.array([0.0, -1.0 if "x" in self.held else 1.0, 0.0])
            self.source.global_force(d * c.global_strength)
        elif c.global_on:
            self.source.global_force(c.global_direction * c.global_strength)
        else:
            self.source.global_force(np.zeros(3))

    def _follow_strength(self) -> None:
        """The push strength is the shared ``force_strength`` (the browser's strength slider
        too; the server sets it from the body), the global force's the shared
        ``global_strength``: take a change made by any viewer."""
        for name, attr in (("force_strength", "strength"), ("global_strength", "global_strength")):
            shared = self.source.params.get(name)
            if shared is not None and shared != self._shared_strength.get(name):
                self._shared_strength[name] = shared
                setattr(self.controls, attr, float(shared))
                if name == "global_strength" and self._global_on():
                    self.update_global_force()

    def set_strength(self, value: float) -> None:
        """Push/pull strength [N per particle], for every viewer (``SetParams``)."""
        self.controls.strength = self._shared_strength["force_strength"] = float(value)
        self.source.set_params(force_strength=float(value))

    def set_global_strength(self, value: float) -> None:
        """Global force strength [N per particle], for every viewer (``SetParams``)."""
        self.controls.global_strength = self._shared_strength["global_strength"] = float(value)
        self.source.set_params(global_strength=float(value))
        if self._global_on():
            self.update_global_force()

    def _global_on(self) -> bool:
        """Whether this client applies a global force now (X / Y held, or E's on)."""
        return "x" in self.held or "y" in self.held or self.controls.global_on

    def _turn_global(self, d_xz: float, d_yz: float) -> None:
        c = self.controls
        c.angle_xz += d_xz
        c.angle_yz += d_yz
        # start from "down", tilt towards +z in the YZ plane, then turn about y (XZ plane)
        v = np.array([0.0, -math.cos(c.angle_yz), math.sin(c.angle_yz)])
        cy, sy = math.cos(c.angle_xz), math.sin(c.angle_xz)
        c.global_direction = np.array([cy * v[0] + sy * v[2], v[1], -sy * v[0] + cy * v[2]])
        if c.global_on:
            self.update_global_force()

    # ----------------------------------------------------------------------- glfw callbacks
    def on_key(self, window, key, scancode, action, mods) -> None:  # noqa: ARG002
        glfw = _glfw()
        if action not in (glfw.PRESS, glfw.RELEASE, glfw.REPEAT):
            return
        name = _key_name(key)
        if name is None:
            return
        if action == glfw.RELEASE:
            self.held.discard(name)
            if name in ("f", "g"):
                self.source.clear_local_force()
            elif name in ("x", "y"):
                self.update_global_force()
            return
        first = action == glfw.PRESS
        if first:
            self.held.add(name)
        c = self.controls
        if name in ("f", "g") and first:
            self.push(1.0 if name == "f" else -1.0)
        elif name == "h" and first:
            self.cut()
        elif name in ("x", "y") and first:
            self.update_global_force()
        elif name == "e" and first:
            c.global_on = not c.global_on
            self.update_global_force()
        elif name in ("left", "right"):
            self._turn_global(0.1 if name == "left" else -0.1, 0.0)
        elif name in ("up", "down"):
            self._turn_global(0.0, 0.1 if name == "up" else -0.1)
        elif name in ("+", "-"):
            self.set_strength(c.strength * (1.25 if name == "+" else 1 / 1.25))
        elif name in (",", "."):
            self.set_global_strength(c.global_strength * (1.25 if name == "." else 1 / 1.25))
        elif name in ("[", "]"):
            c.pick_size = float(np.clip(c.pick_size * (1.25 if name == "]" else 0.8), 2, 400))
        elif name in MODE_KEYS and first:
            self.set_mode(MODE_KEYS[name])
        elif name == "t" and first:
            i = (
                TEXTURE_CYCLE.index(self.renderer.texture_name)
                if (self.renderer.texture_name in TEXTURE_CYCLE)
                else 0
            )
            self.set_texture(TEXTURE_CYCLE[(i + 1) % len(TEXTURE_CYCLE)])
        elif name == "p" and first:
            self.renderer.per_pixel = not self.renderer.per_pixel
        elif name in ("k", "l"):
            k = float(self.source.params.get("stiffness", 500.0))
            self.source.set_params(stiffness=k * (1.25 if name == "l" else 1 / 1.25))
        elif name == "n" and first:
            n = int(self.source.params.get("neighbours", 26))
            self.source.set_params(neighbours={6: 18, 18: 26}.get(n, 6))
        elif name == "v" and first:
            self.source.set_params(volume=not bool(self.source.params.get("volume", False)))
        elif name == "r" and first:
            self.source.reload()
        elif name == "space" and first:
            self.source.toggle_pause()
        elif name in ("escape", "q") and first:
            glfw.set_window_should_close(self.window, True)

    def on_cursor(self, window, x, y) -> None:  # noqa: ARG002
        if self.drag_from is not None:
            self.camera.orbit(x - self.drag_from[0], y - self.drag_from[1])
            self.drag_from = (x, y)
        self.cursor = (float(x), float(y))
        if self.held & {"f", "g"}:  # keep pushing what is under the moving cursor
            self.push(1.0 if "f" in self.held else -1.0)

    def on_mouse_button(self, window, button, action, mods) -> None:  # noqa: ARG002
        glfw = _glfw()
        if button == glfw.MOUSE_BUTTON_LEFT:
            self.drag_from = self.cursor if action == glfw.PRESS else None
        elif button == glfw.MOUSE_BUTTON_RIGHT:
            self.start_grab() if action == glfw.PRESS else self.end_grab()

    def on_scroll(self, window, dx, dy) -> None:  # noqa: ARG002
        self.camera.move(forward=0.1 * dy * self.camera.distance, right=0.0)

    # ------------------------------------------------------------------------------- loop
    def _move_camera(self, dt: float) -> None:
        speed = 0.8 * self.camera.distance * dt
        forward = ("w" in self.held) - ("s" in self.held)
        right = ("d" in self.held) - ("a" in self.held)
        if forward or right:
            self.camera.move(forward=forward * speed, right=right * speed)

    def step(self, dt: float = 1 / 60) -> bool:
        """One iteration: events, new data from the source, draw (no swap: :meth:`present`).
        Returns whether a body was drawn (False until topology and a frame have arrived)."""
        glfw = _glfw()
        glfw.poll_events()
        self._move_camera(dt)
        self.drag_grab()
        self.source.poll()
        self._follow_strength()
        topology = self.source.topology
        if topology is not None and topology.version != self._topology_version:
            self.renderer.set_topology(topology)
            self._topology_version = topology.version
        frame = self.source.frame
        if frame is not None and topology is not None:
            if frame.topology_version != topology.version:
                frame = None
        if frame is not None and not self._framed and frame.positions is not None:
            alive = np.asarray(topology.alive, bool)
            if alive.any():  # look at the body where it first shows, and down to the floor
                pts = np.asarray(frame.positions)[alive]  # (y = 0) that bodies drop onto
                lo, hi = pts.min(axis=0), pts.max(axis=0)
                lo[1] = min(lo[1], 0.0) if lo[1] < 1.0 else lo[1]
                self.camera.frame_bounds(lo, hi)
                self._framed = True
        w, h = self.view_size
        t0 = time.perf_counter()
        self.renderer.draw(self.mode, frame, self.camera, w, h)
        if self.panel is not None:
            self.panel.draw()
        from OpenGL import GL

        GL.glFinish()
        self.draw_ms.append((time.perf_counter() - t0) * 1e3)
        self.frame_count += 1
        if self.source.notices:
            self.last_notice = self.source.notices[-1]
        self._update_title()
        return frame is not None and topology is not None

    def present(self) -> None:
        _glfw().swap_buffers(self.window)

    def _update_title(self) -> None:
        now = time.perf_counter()
        if now - self._last_title < 0.5:
            return
        self._last_title = now
        recent = self.draw_ms[-30:]
        frame = self.source.frame
        topo = self.source.topology
        alive = int(np.count_nonzero(topo.alive)) if topo is not None else 0
        parts = [
            self.title,
            self.mode,
            f"draw {np.median(recent):.1f} ms" if recent else "",
            f"{alive} particles",
            f"t={frame.time:.2f} s" if frame is not None else "connecting",
            f"step {frame.step_ms:.1f} ms" if frame is not None and frame.step_ms else "",
            "paused" if frame is not None and frame.paused else "",
            f"F={self.controls.strength:.2g} N",
            f"k={self.source.params['stiffness']:.3g}" if "stiffness" in self.source.params else "",
            f"tex {self.renderer.texture_name}" if self.mode == "mesh" else "",
            self.last_notice[:60],
        ]
        _glfw().set_window_title(self.window, " | ".join(p for p in parts if p))

    def should_close(self) -> bool:
        return bool(_glfw().window_should_close(self.window)) or self.source.closed

    def run(
        self,
        frames: int | None = None,
        *,
        screenshot: str | Path | None = None,
        fps: float = 60.0,
        wait: float = 60.0,
    ) -> None:
        """Draw until the window closes, or until ``frames`` frames showing the body have been
        drawn (frames before the first data do not count; after ``wait`` seconds without any
        data this raises :class:`UserError`); then save ``screenshot``. ``fps`` caps the frame
        rate (0: uncapped)."""
        start = last = time.perf_counter()
        drawn = 0
        while not self.should_close():
            now = time.perf_counter()
            drawn += bool(self.step(now - last))
            last = now
            if frames is not None and drawn >= frames:
                break
            if not drawn and now - start > wait:
                raise UserError(f"no frame from the simulation within {wait:g} s")
            self.present()
            if fps > 0:
                pause = 1.0 / fps - (time.perf_counter() - now)
                if pause > 0:
                    time.sleep(pause)
        if screenshot is not None:
            self.save_screenshot(screenshot)
        if self.source.closed and self.source.close_reason:
            raise UserError(f"server closed the connection: {self.source.close_reason}")

    def screenshot(self) -> np.ndarray:
        """What the window shows now, ``(height, width, 3) uint8`` (top row first)."""
        return self.renderer.read_pixels(*self.size)

    def save_screenshot(self, path: str | Path) -> Path:
        from PIL import Image

        path = Path(path)
        if path.parent and not path.parent.exists():
            raise UserError(f"{path}: folder {path.parent} does not exist")
        Image.fromarray(self.screenshot()).save(path)
        return path

    def close(self) -> None:
        glfw = _glfw()
        self.source.close()
        if self.panel is not None:
            self.panel.close()
            self.panel = None
        if self.window:
            glfw.destroy_window(self.window)
            self.window = None
        glfw.terminate()


def _key_name(key: int) -> str | None:
    glfw = _glfw()
    special = {
        glfw.KEY_LEFT: "left",
        glfw.KEY_RIGHT: "right",
        glfw.KEY_UP: "up",
        glfw.KEY_DOWN: "down",
        glfw.KEY_SPACE: "space",
        glfw.KEY_ESCAPE: "escape",
        glfw.KEY_EQUAL: "+",
        glfw.KEY_KP_ADD: "+",
        glfw.KEY_MINUS: "-",
        glfw.KEY_KP_SUBTRACT: "-",
        glfw.KEY_LEFT_BRACKET: "[",
        glfw.KEY_RIGHT_BRACKET: "]",
        glfw.KEY_COMMA: ",",
        glfw.KEY_PERIOD: ".",
    }
    if key in special:
        return special[key]
    if glfw.KEY_A <= key <= glfw.KEY_Z:
        return chr(ord("a") + key - glfw.KEY_A)
    if glfw.KEY_0 <= key <= glfw.KEY_9:
        return chr(ord("0") + key - glfw.KEY_0)
    return None
