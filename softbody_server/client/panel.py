"""The native client's control panel: Dear ImGui (imgui-bundle) beside the 3D view.

The thesis's native program had a GLUI panel beside its view; this is the same on the client's
own glfw window and OpenGL context. It holds:

- **Stats**: frames per second, draw time, particles, springs, vertices, simulated time, step
  time, latency of the last frame, the last notice from the server;
- **View** (this client only): render mode, volume texture, texture repeat, per-pixel Phong;
- **Forces**: the push/pull strength the keys F/G send [N], the picking rectangle, the global
  force (its strength [N per particle], keys , / .; on/off, its direction in the XZ and YZ
  planes) and the press-down / press-up buttons (held, like the keys X/Y); Reload; Pause
  (``--local``);
- **Parameters** (shared: every viewer of the server sees them): every live entry of
  :data:`softbody_server.params.SCHEMA`, the same schema that drives the browser viewer's
  sliders. A change is one ``SetParams`` protocol message; a refusal comes back as a notice.

The panel is a fixed ImGui window of :data:`PANEL_WIDTH` pixels on the right of the window; the
3D view gets the rest (:meth:`Panel.view_width`). A window narrower than :data:`MIN_WINDOW`
shows the view only. F1 shows / hides the panel.

Input: the panel takes over the window's glfw callbacks and forwards each event to ImGui first;
the client's own handlers get it unless ImGui wants it (the cursor is over the panel, a slider
is being dragged, a text field has the keyboard).
"""

from __future__ import annotations

import math
import time

import numpy as np

from softbody_server import params as schema

PANEL_WIDTH = 340
"""Width of the panel [window pixels]."""

MIN_WINDOW = 2 * PANEL_WIDTH
"""Narrower windows show no panel (the view would be too small)."""

PANEL_BACKGROUND = (0.13, 0.14, 0.17)
"""The panel's (opaque) background colour, RGB in 0..1."""


def _imgui():
    from imgui_bundle import imgui

    return imgui


class Panel:
    """The ImGui panel of one :class:`~softbody_server.client.app.ClientApp` window.

    ``rects`` maps a control's name (a parameter name, ``"mode"``, ``"texture"``,
    ``"strength"``, ...) to its ``(x0, y0, x1, y1)`` window-pixel rectangle as last drawn, so
    tests (and scripts) can find a control on screen.
    """

    def __init__(self, app) -> None:
        import glfw
        from imgui_bundle.python_backends.glfw_backend import GlfwRenderer

        imgui = _imgui()
        self.app = app
        self.visible = True
        self.context = imgui.create_context()
        imgui.set_current_context(self.context)
        io = imgui.get_io()
        io.set_ini_filename(None)  # never write an imgui.ini next to the user's files
        imgui.style_colors_dark()
        style = imgui.get_style()
        style.window_rounding = 0.0
        style.set_color_(imgui.Col_.window_bg, imgui.ImVec4(*PANEL_BACKGROUND, 1.0))
        self.renderer = GlfwRenderer(app.window, attach_callbacks=False)
        self.rects: dict[str, tuple[float, float, float, float]] = {}
        self._ranges: dict[str, tuple[float, float]] = {}
        self._held_press: str | None = None
        #: per parameter, the value shown before the last change sent (put back when the
        #: server refuses the change: its notice starts with the parameter's name)
        self._before: dict[str, object] = {}
        self._seen_notice: str | None = None
        self._view_buttons: set[int] = set()  # mouse buttons pressed on the view, still held
        self._last_frame = time.perf_counter()
        self._fps = 0.0
        window = app.window
        glfw.set_key_callback(window, self.on_key)
        glfw.set_char_callback(window, self.on_char)
        glfw.set_cursor_pos_callback(window, self.on_cursor)
        glfw.set_mouse_button_callback(window, self.on_mouse_button)
        glfw.set_scroll_callback(window, self.on_scroll)

    # ------------------------------------------------------------------------------ layout
    @property
    def shown(self) -> bool:
        import glfw

        return self.visible and glfw.get_window_size(self.app.window)[0] >= MIN_WINDOW

    def view_width(self, framebuffer_width: int) -> int:
        """Framebuffer pixels left to the 3D view (the panel takes the right-hand side)."""
        if not self.shown:
            return framebuffer_width
        import glfw

        ww = max(glfw.get_window_size(self.app.window)[0], 1)
        return max(1, framebuffer_width - round(PANEL_WIDTH * framebuffer_width / ww))

    def _over_panel(self, x: float) -> bool:
        import glfw

        return self.shown and x >= glfw.get_window_size(self.app.window)[0] - PANEL_WIDTH

    def wants_mouse(self) -> bool:
        imgui = _imgui()
        imgui.set_current_context(self.context)
        return self.shown and (
            imgui.get_io().want_capture_mouse or self._over_panel(self.app.cursor[0])
        )

    def wants_keyboard(self) -> bool:
        imgui = _imgui()
        imgui.set_current_context(self.context)
        return self.shown and imgui.get_io().want_capture_keyboard

    # --------------------------------------------------------------------- glfw callbacks
    def on_key(self, window, key, scancode, action, mods) -> None:
        import glfw

        imgui = _imgui()
        imgui.set_current_context(self.context)
        self.renderer.keyboard_callback(window, key, scancode, action, mods)
        if key == glfw.KEY_F1 and action == glfw.PRESS:
            self.visible = not self.visible
            return
        if action == glfw.RELEASE or not self.wants_keyboard():
            self.app.on_key(window, key, scancode, action, mods)  # releases always: no stuck keys

    def on_char(self, window, char) -> None:
        imgui = _imgui()
        imgui.set_current_context(self.context)
        self.renderer.char_callback(window, char)

    def on_cursor(self, window, x, y) -> None:
        imgui = _imgui()
        imgui.set_current_context(self.context)
        imgui.get_io().add_mouse_pos_event(float(x), float(y))
        # a drag that began on the view stays the view's, over the panel too
        if self._view_buttons or not (self.wants_mouse() or self._over_panel(x)):
            self.app.on_cursor(window, x, y)
        else:
            self.app.cursor = (float(x), float(y))

    def on_mouse_button(self, window, button, action, mods) -> None:
        import glfw

        imgui = _imgui()
        imgui.set_current_context(self.context)
        imgui.get_io().add_mouse_button_event(button, action == glfw.PRESS)
        if action == glfw.PRESS and not self.wants_mouse():
            self._view_buttons.add(button)
            self.app.on_mouse_button(window, button, action, mods)
        elif action == glfw.RELEASE:  # releases always pass: nothing stays held
            self._view_buttons.discard(button)
            self.app.on_mouse_button(window, button, action, mods)

    def on_scroll(self, window, dx, dy) -> None:
        imgui = _imgui()
        imgui.set_current_context(self.context)
        self.renderer.scroll_callback(window, dx, dy)
        if not self.wants_mouse():
            self.app.on_scroll(window, dx, dy)

    # -------------------------------------------------------------------------------- draw
    def draw(self) -> None:
        """Build and draw the panel over the current frame (after the 3D view)."""
        if not self.shown:
            return
        imgui = _imgui()
        imgui.set_current_context(self.context)
        now = time.perf_counter()
        dt = max(now - self._last_frame, 1e-6)
        self._last_frame = now
        self._fps = 0.9 * self._fps + 0.1 / dt if self._fps else 1.0 / dt
        self.renderer.process_inputs()
        imgui.new_frame()
        self._build()
        imgui.render()
        self.renderer.render(imgui.get_draw_data())

    def close(self) -> None:
        imgui = _imgui()
        if self.context is not None:
            imgui.set_current_context(self.context)
            self.renderer.shutdown()
            imgui.destroy_context(self.context)
            self.context = None

    # ------------------------------------------------------------------------------- build
    def _remember(self, name: str) -> None:
        imgui = _imgui()
        a, b = imgui.get_item_rect_min(), imgui.get_item_rect_max()
        self.rects[name] = (a.x, a.y, b.x, b.y)

    def _build(self) -> None:
        import glfw

        imgui = _imgui()
        ww, wh = glfw.get_window_size(self.app.window)
        imgui.set_next_window_pos(imgui.ImVec2(ww - PANEL_WIDTH, 0))
        imgui.set_next_window_size(imgui.ImVec2(PANEL_WIDTH, wh))
        flags = (
            imgui.WindowFlags_.no_move
            | imgui.WindowFlags_.no_resize
            | imgui.WindowFlags_.no_collapse
            | imgui.WindowFlags_.no_saved_settings
            | imgui.WindowFlags_.no_bring_to_front_on_focus
        )
        imgui.begin("softbody", None, flags)
        imgui.push_item_width(-150)
        self._stats()
        self._view()
        self._forces()
        self._parameters()
        imgui.pop_item_width()
        imgui.end()

    def _stats(self) -> None:
        imgui = _imgui()
        app = self.app
        source = app.source
        frame, topo = source.frame, source.topology
        imgui.separator_text("Stats")
        recent = app.draw_ms[-30:]
        alive = int(np.count_nonzero(topo.alive)) if topo is not None else 0
        springs = len(topo.springs) if topo is not None else 0
        vertices = len(topo.mesh_rest) if topo is not None else 0
        imgui.text(f"{self._fps:5.1f} frames/s, draw {np.median(recent) if recent else 0:.1f} ms")
        imgui.text(f"{alive} particles, {springs} springs")
        imgui.text(f"{vertices} mesh vertices")
        if frame is None:
            imgui.text("waiting for the first frame")
        else:
            state = "paused" if frame.paused else "running"
            imgui.text(f"t = {frame.time:.2f} s ({state})")
            imgui.text(f"step {frame.step_ms:.2f} ms")
        self._remember("stats")
        if app.last_notice:
            imgui.push_style_color(imgui.Col_.text, imgui.ImVec4(1.0, 0.75, 0.3, 1.0))
            imgui.text_wrapped(app.last_notice[:200])
            imgui.pop_style_color()

    def _view(self) -> None:
        from softbody_server.client.app import TEXTURE_CYCLE
        from softbody_server.client.renderer import MODES

        imgui = _imgui()
        app = self.app
        imgui.separator_text("View (this client)")
        changed, i = imgui.combo("render mode", MODES.index(app.mode), list(MODES))
        self._remember("mode")
        if changed:
            app.set_mode(MODES[i])
        textures = list(TEXTURE_CYCLE)
        if app.renderer.texture_name not in textures:
            textures.append(app.renderer.texture_name)
        changed, i = imgui.combo("texture", textures.index(app.renderer.texture_name), textures)
        self._remember("texture")
        if changed:
            app.set_texture(textures[i])
        r = app.renderer
        _, r.texture_repeat = imgui.slider_float("repeat [1/m]", r.texture_repeat, 0.25, 8.0)
        _, r.per_pixel = imgui.checkbox("per-pixel Phong (P)", r.per_pixel)

    def _global_strength(self) -> None:
        """The global force's strength slider (keys , / .): 0 to 10 times the body's default."""
        from softbody_server.runtime.push import GLOBAL_SLIDER_RANGE, strength_slider
        from softbody_server.runtime.wire import body_global_strength

        imgui = _imgui()
        app, source = self.app, self.app.source
        c = app.controls
        mass = source.params.get("particle_mass")
        default = body_global_strength(source.params) if mass else 0.15
        top = max(strength_slider(default, GLOBAL_SLIDER_RANGE)["max"], c.global_strength)
        changed, value = imgui.slider_float(
            "global [N/particle]", c.global_strength, 0.0, top, "%.3g"
        )
        self._remember("global_strength")
        imgui.set_item_tooltip(
            "[N] on every particle: the global force (E, the arrows) and press down / up "
            f"(X / Y); shared with every viewer (global_strength); the body's default "
            f"{default:.3g} (1.5 times the particle weight)"
        )
        if changed:
            self._before["global_strength"] = source.params.get("global_strength")
            app.set_global_strength(value)

    def _forces(self) -> None:
        imgui = _imgui()
        app = self.app
        c = app.controls
        imgui.separator_text("Forces")
        source = app.source
        top = source.push_max if source.push_max > 0 else 20.0  # the browser's range
        changed, value = imgui.slider_float(
            "push [N/particle]", c.strength, 0.0, max(top, c.strength), "%.3g"
        )
        self._remember("strength")
        default = f"; the body's default {source.push_strength:.3g}" if source.push_max else ""
        imgui.set_item_tooltip(
            "[N] per picked particle, along the view direction (keys F / G), balanced by the "
            "body around the click (it dents, it does not move the body); shared with every "
            f"viewer (force_strength){default}"
        )
        if changed:
            self._before["force_strength"] = source.params.get("force_strength")
            app.set_strength(value)
        _, c.pick_size = imgui.slider_float("pick [px]", c.pick_size, 2.0, 400.0, "%.0f")
        imgui.set_item_tooltip("the picking rectangle around the cursor (keys [ / ])")
        self._global_strength()
        changed, c.global_on = imgui.checkbox("global force (E)", c.global_on)
        self._remember("global_on")
        xz, yz = math.degrees(c.angle_xz), math.degrees(c.angle_yz)
        ch_xz, xz = imgui.slider_float("XZ angle", xz, -180.0, 180.0, "%.0f deg")
        ch_yz, yz = imgui.slider_float("YZ angle", yz, -180.0, 180.0, "%.0f deg")
        if ch_xz or ch_yz:
            app._turn_global(math.radians(xz) - c.angle_xz, math.radians(yz) - c.angle_yz)
        elif changed:
            app.update_global_force()
        d = c.global_direction
        imgui.text(f"direction ({d[0]:+.2f}, {d[1]:+.2f}, {d[2]:+.2f})")
        # press down / up while the button is held (the keys X / Y)
        imgui.button("press down (X)")
        down = imgui.is_item_active()
        imgui.same_line()
        imgui.button("press up (Y)")
        up = imgui.is_item_active()
        pressed = "x" if down else "y" if up else None
        if pressed != self._held_press:
            app.held.discard("x")
            app.held.discard("y")
            if pressed:
                app.held.add(pressed)
            self._held_press = pressed
            app.update_global_force()
        if imgui.button("reload (R)"):
            app.source.reload()
        imgui.same_line()
        if imgui.button("pause (space)"):
            app.source.toggle_pause()
        imgui.set_item_tooltip("--local only: the protocol has no pause message")

    def send(self, name: str, value) -> None:
        """Send one parameter change (``SetParams``), remembering the value it replaces."""
        source = self.app.source
        self._before[name] = source.params.get(name)
        source.set_params(**{name: value})

    def _take_refusals(self) -> None:
        """The server refused a change (a notice ``"name: why"``): show its value again."""
        notices = self.app.source.notices
        last = notices[-1] if notices else None
        if last is None or last is self._seen_notice:
            return
        self._seen_notice = last
        name = last.split(":", 1)[0]
        if name in self._before:
            self.app.source.params[name] = self._before.pop(name)

    def _parameters(self) -> None:
        imgui = _imgui()
        self._take_refusals()
        source = self.app.source
        imgui.separator_text("Parameters (shared)")
        imgui.text_wrapped("Every viewer of this server sees these.")
        for name in schema.LIVE:
            if name not in source.params or name in ("force_strength", "global_strength"):
                continue
            value = source.params[name]
            p = schema.SCHEMA[name]
            label = f"{name} [{p.unit}]" if p.unit else name
            changed, new = self._control(p, label, value)
            self._remember(name)
            tip = p.help + (f" ({p.describe_range()})" if p.describe_range() else "")
            imgui.set_item_tooltip(tip.replace("\\|", "|"))
            if changed:
                try:
                    new = p.check(new)
                except Exception as exc:  # noqa: BLE001 - shown, nothing sent
                    self.app.last_notice = str(exc)
                    continue
                self.send(name, new)

    def _range(self, name: str, value: float) -> tuple[float, float]:
        """A slider's range, fixed while its value stays inside (a range that followed the
        value would move under the cursor while dragging)."""
        lo, hi = self._ranges.get(name, (math.inf, -math.inf))
        if not lo <= value <= hi:
            lo, hi, _ = schema.gui_range(name, value)
            self._ranges[name] = (lo, hi)
        return lo, hi

    def _control(self, p, label: str, value):
        imgui = _imgui()
        k = p.kind
        if k == "bool":
            return imgui.checkbox(label, bool(value))
        if k == "choice":
            items = [str(c) for c in p.choices]
            i = items.index(str(value)) if str(value) in items else 0
            changed, i = imgui.combo(label, i, items)
            return changed, p.choices[i]
        if k == "substeps":
            auto = value == "auto"
            changed, auto_now = imgui.checkbox("auto substeps", auto)
            if changed:
                return True, "auto" if auto_now else 1
            if auto:
                return False, value
            return imgui.slider_int(label, int(value), 1, max(100, int(value)))
        if k == "int":
            return imgui.input_int(label, int(value))
        if k == "vec3":
            lo, hi, _ = schema.gui_range(p.name, 0.0)
            v = [float(x) for x in value]
            lo, hi = min(lo, *v), max(hi, *v)
            changed, v = imgui.slider_float3(label, v, lo, hi, "%.1f")
            return changed, tuple(v)
        lo, hi = self._range(p.name, float(value))
        fmt = "%.4g"
        return imgui.slider_float(label, float(value), lo, hi, fmt)
