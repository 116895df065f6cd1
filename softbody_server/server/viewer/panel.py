"""The viewer's GUI panel: its controls, and the one gate every viewer input passes.

Every value that arrives from a browser is untrusted: viser casts it to the control's type but
checks neither a dropdown's options nor a slider's range. Two gates check each value against its
control (a dropdown's options, a slider's or number's range and type, a checkbox's bool): the
*update gate* (:meth:`Panel.install`, a message handler run before viser's own) drops a bad
value from the browser's message before viser stores, casts or broadcasts it; :meth:`Panel.on`
checks again what the callback is about to see (also for values set on the server) and puts a
refused one back to the last accepted value. Either way the viewer that sent it is notified.
A callback that fails reports to its viewer too (a ``UserError`` with its message, anything
else as an internal error, logged with its traceback): nothing is left in viser's thread pool.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from softbody_server.errors import UserError
from softbody_server.params import LIVE, SCHEMA, gui_slider
from softbody_server.runtime.push import (  # noqa: F401  (re-exported)
    GLOBAL_SLIDER_RANGE,
    pick_radius,
    strength_slider,
)

#: the live parameters the Physics folder lists by hand (own labels, ranges, conversions); every
#: other live parameter gets a control from the schema (:meth:`Panel.build_more`)
HAND_LISTED = frozenset(
    ("stiffness", "damping", "particle_mass", "gravity", "force_strength", "global_strength",
     "integrator", "neighbours", "volume")
)  # fmt: skip
log = logging.getLogger("softbody.server")

TOOLS = ("push", "pull", "cut")
NEIGHBOURHOODS = ("6", "18", "26")


def check_value(handle, value: Any) -> Any:
    """``value`` if the control ``handle`` could have produced it, else ``UserError``."""
    import viser

    if isinstance(handle, (viser.GuiButtonHandle, viser.GuiUploadButtonHandle)):
        return value  # a click; an upload's name and size are checked by its action
    label = handle.label
    if isinstance(handle, viser.GuiDropdownHandle):
        if not isinstance(value, str) or value not in handle.options:
            raise UserError(f"{label}: {str(value)[:40]!r} is not one of the choices")
        return value
    if isinstance(handle, (viser.GuiSliderHandle, viser.GuiNumberHandle)):
        lo, hi = handle.min, handle.max
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        ok = ok and math.isfinite(value) and (lo is None or value >= lo)
        ok = ok and (hi is None or value <= hi)
        if not ok:
            raise UserError(f"{label}: {str(value)[:40]} is outside [{lo:g}, {hi:g}]")
        return value
    if isinstance(handle, viser.GuiCheckboxHandle) and not isinstance(value, bool):
        raise UserError(f"{label}: expected on or off")
    return value


class Panel:
    """The GUI controls (viser handles as attributes ``gui_*`` of the viewer) and :meth:`on`.

    Args:
        gui: ``viser.ViserServer.gui``.
        notify: ``notify(client, title, body)`` shows a notification to one viewer.
    """

    def __init__(self, gui, notify: Callable[..., None]) -> None:
        self.gui = gui
        self._notify = notify
        self._accepted: dict[int, Any] = {}
        self._local = threading.local()
        self._controls: dict[str, tuple[Any, str]] = {}  # uuid -> (handle, what)

    def install(self, server, notify_id: Callable[[int, str, str], None]) -> None:
        """Put the update gate in front of viser's handler of ``GuiUpdateMessage`` (viser 1.1
        calls a message's handlers in order)."""
        from viser import _messages

        handlers = server.gui._websock_interface._incoming_handlers
        handlers.setdefault(_messages.GuiUpdateMessage, []).insert(0, self._gate)
        self._notify_id = notify_id
        self._server = server

    def _gate(self, client_id: int, message) -> None:
        control = self._controls.get(message.uuid)
        if control is None or "value" not in message.updates:
            return
        handle, what = control
        try:
            check_value(handle, message.updates["value"])
        except UserError as exc:
            del message.updates["value"]  # viser sees no change: nothing stored or broadcast
            log.info("%s rejected: %s", what, exc)
            self._notify_id(client_id, f"{what} rejected", str(exc))

    # ------------------------------------------------------------------------ the gate
    def on(self, handle, action: Callable[[Any, Any], None], *, what: str) -> None:
        """Call ``action(client, value)`` when ``handle`` changes (or is clicked), after
        :func:`check_value`; report refusals and failures to the viewer that caused them."""
        self._accepted[id(handle)] = handle.value
        self._controls[handle._impl.uuid] = (handle, what)  # viser 1.1: the handle's wire id

        def callback(event) -> None:
            if getattr(self._local, "quiet", False):
                return  # the server itself put a value back
            client = event.client
            self.run(client, what, lambda: self._accept(handle, action, client))

        import viser

        if isinstance(handle, viser.GuiButtonHandle):
            handle.on_click(callback)
        elif isinstance(handle, viser.GuiUploadButtonHandle):
            handle.on_upload(callback)
        else:
            handle.on_update(callback)

    def _accept(self, handle, action, client) -> None:
        value = handle.value
        try:
            value = check_value(handle, value)
        except UserError:
            self.set_quietly(handle, self._accepted.get(id(handle)))
            raise
        self._accepted[id(handle)] = value
        action(client, value)

    def forget(self, handle) -> None:
        """Drop a control that went with its browser (a view's)."""
        self._controls.pop(handle._impl.uuid, None)
        self._accepted.pop(id(handle), None)

    def value(self, handle) -> Any:
        """The control's last accepted value (what the server acts on)."""
        return self._accepted.get(id(handle), handle.value)

    def run(self, client, what: str, fn: Callable[[], None]) -> None:
        """Run ``fn``; a failure becomes a notification to ``client`` (and a log line)."""
        try:
            fn()
        except UserError as exc:
            self._notify(client, f"{what} rejected", str(exc))
        except Exception as exc:
            log.exception("%s failed", what)
            self._notify(client, f"{what} failed", f"internal error ({type(exc).__name__})")

    def set_quietly(self, handle, value) -> None:
        """Show ``value`` in every browser without running the control's callbacks."""
        if value is None or handle.value == value:
            return
        self._local.quiet = True
        try:
            handle.value = value
            self._accepted[id(handle)] = handle.value
        finally:
            self._local.quiet = False

    # ----------------------------------------------------------------------- the folders
    def build_status(self) -> None:
        """A line above the folders for what the server is doing at start (hidden when empty):
        ``ViewerApp.set_status``."""
        self.gui_status = self.gui.add_markdown("", visible=False)

    def build_model(self, source: str, sources: Sequence[str], resolution: int) -> None:
        gui = self.gui
        self.gui_model_folder = gui.add_folder("Model")
        with self.gui_model_folder:
            self.gui_model = gui.add_dropdown("Mesh / scene", sources, initial_value=source)
            self.gui_upload = gui.add_upload_button("Upload mesh")
            self.gui_grid = gui.add_slider(
                "Grid size [cells]",
                **gui_slider("resolution", int(resolution)),
                hint="cells along the longest side; applied by Reload model",
            )
            self.gui_reload = gui.add_button("Reload model")

    def build_texture(self, textures: Sequence[str], texture: str, repeat: float, *, gui=None,
                      into=None, order: float | None = None) -> None:  # fmt: skip
        """The Texture folder in ``gui`` (a browser's own ``client.gui``), its controls set as
        ``gui_*`` attributes of ``into`` (a :class:`~.views.View`; default: this panel)."""
        gui, into = gui or self.gui, into or self
        with gui.add_folder("Texture (this browser)", order=order):
            tex = list(textures) or [texture]
            into.gui_texture = gui.add_dropdown(
                "Volume", tex, initial_value=texture if texture in tex else tex[0]
            )
            into.gui_texture_upload = gui.add_upload_button("Load .npy volume")
            into.gui_repeat = gui.add_slider(
                "Repeat", min=0.5, max=8.0, step=0.5, initial_value=repeat
            )

    def build_view(self, modes: Sequence[str], mode: str, *, gui=None, into=None,
                   order: float | None = None, mesh_with_lattice: bool = True) -> None:  # fmt: skip
        """The View folder (render mode, mesh with lattice): like :meth:`build_texture`."""
        gui, into = gui or self.gui, into or self
        with gui.add_folder("View (this browser)", order=order):
            into.gui_mode = gui.add_dropdown("Render mode", tuple(modes), initial_value=mode)
            into.gui_show_mesh = gui.add_checkbox(
                "Mesh with lattice", initial_value=bool(mesh_with_lattice),
                hint="the mesh drawn translucent over the lattice modes",
            )  # fmt: skip
            gui.add_markdown("*Render mode, texture and camera are this browser's own.*")

    def build_physics(
        self,
        params: Mapping[str, Any],
        integrators: Sequence[str],
        paused: bool,
        strength: float | None = None,
    ) -> None:
        """``strength``: the push/pull strength set from the body [N per particle]
        (:func:`~.picking.push_strength`; ``None``: the parameter's value)."""
        gui = self.gui
        k, b, m = (float(params[n]) for n in ("stiffness", "damping", "particle_mass"))
        s = float(params["force_strength"] if strength is None else strength)
        with gui.add_folder("Physics"):
            gui.add_markdown(
                "*Shared: these parameters act on the one simulation every viewer sees. "
                "The View and Texture folders and the camera are this browser's own.*"
            )
            self.gui_neighbours = gui.add_dropdown(
                "Neighbourhood", NEIGHBOURHOODS, initial_value=str(int(params["neighbours"]))
            )
            # ranges from the parameter schema; they always contain the current value
            self.gui_k = gui.add_slider("Stiffness k [N/m]", **gui_slider("stiffness", k))
            self.gui_b = gui.add_slider("Damping b [N s/m]", **gui_slider("damping", b))
            self.gui_mass = gui.add_slider("Particle mass [kg]", **gui_slider("particle_mass", m))
            self.gui_gravity = gui.add_slider(
                "Gravity y [m/s²]", **gui_slider("gravity", float(np.asarray(params["gravity"])[1]))
            )
            self.gui_strength = gui.add_slider(
                "Force strength [N/particle]", **strength_slider(s),
                hint="a click's push or pull [N] on each picked particle, along the view "
                     "direction, balanced by the body around the click (no net force or "
                     "torque: it dents the body, it does not move it); the default (a 5.5 % "
                     "static dent) and the range are set from the body (its stiffness, cell "
                     "size and size); the global force has its own strength (External force)",
            )  # fmt: skip
            self.gui_integrator = gui.add_dropdown(
                "Integrator", tuple(integrators), initial_value=str(params["integrator"])
            )
            self.gui_volume = gui.add_checkbox(
                "Inversion recovery", initial_value=bool(params.get("volume", False)),
                hint="each cell resists volume change and inversion, so a body pushed through "
                     "itself or folded flat comes back (the scene's [effects.volume])",
            )  # fmt: skip
            self.build_more(params)
            self.gui_pause = gui.add_checkbox("Pause", initial_value=bool(paused))
            self.gui_step = gui.add_button("Single step")
            self.gui_reset = gui.add_button("Reset")

    def build_more(self, params: Mapping[str, Any]) -> None:
        """One control per live schema parameter that the folder above does not list by hand
        (:data:`HAND_LISTED`), made from the schema (range, unit, help): a new live
        ``params.Param`` entry appears here with no other change. ``gui_more``: name -> handle."""
        self.gui_more: dict[str, Any] = {}
        gui = self.gui
        with gui.add_folder("More parameters", expand_by_default=False):
            for name in LIVE:
                p = SCHEMA[name]
                if name in HAND_LISTED or p.kind not in ("float", "int", "bool", "choice"):
                    continue  # vec3 / substeps: listed by hand, or native panel / scene only
                label = f"{name.replace('_', ' ')} [{p.unit}]" if p.unit else name.replace("_", " ")
                current = params.get(name, p.default)
                if p.kind == "bool":
                    handle = gui.add_checkbox(label, initial_value=bool(current), hint=p.help)
                elif p.kind == "choice":
                    choices = tuple(str(c) for c in p.choices)
                    handle = gui.add_dropdown(
                        label, choices, initial_value=str(current), hint=p.help
                    )
                else:
                    handle = gui.add_slider(label, **gui_slider(name, current), hint=p.help)
                self.gui_more[name] = handle

    def build_interaction(self, cell_size: float = 0.0, global_strength: float = 0.15) -> None:
        """``global_strength``: the global force [N per particle] set from the body
        (:func:`~softbody_server.runtime.push.global_strength`)."""
        gui = self.gui
        radius = pick_radius(cell_size)
        with gui.add_folder("Interaction"):
            self.gui_tool = gui.add_dropdown("Click tool", TOOLS, initial_value="push")
            self.gui_radius = gui.add_slider(
                "Pick radius [m]", min=0.01, max=max(0.5, 4.0 * radius), step=0.01,
                initial_value=radius,
                hint="particles this close to the clicked point are pushed, pulled or cut",
            )  # fmt: skip
        with gui.add_folder("External force"):
            self.gui_xz = gui.add_slider("Direction in XZ [°]", min=-180, max=180, step=5,
                                         initial_value=0)  # fmt: skip
            self.gui_yz = gui.add_slider("Direction in YZ [°]", min=-90, max=90, step=5,
                                         initial_value=0)  # fmt: skip
            self.gui_global_strength = gui.add_slider(
                "Global force [N/particle]",
                **strength_slider(global_strength, GLOBAL_SLIDER_RANGE),
                hint="the global force (toggle, G, X, Y) on every particle; the default is 1.5 "
                     "times the particle weight (a lift pulse raises the body at 0.5 g, about "
                     "half a metre; press down loads it with 2.5 times its weight), the range "
                     "0 to 10 times it",
            )  # fmt: skip
            self.gui_global = gui.add_checkbox("Apply global force (toggle)", initial_value=False)
            self.gui_pulse = gui.add_button("Apply global force (hold: G)")
            self.gui_press = gui.add_button("Press down (hold: X)")
            self.gui_lift = gui.add_button("Lift up (hold: Y)")

    def build_stats(self) -> None:
        gui = self.gui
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
            from softbody_server.record import RECORD_LABEL, attach_record_button

            self.gui_record = gui.add_button(RECORD_LABEL)  # a .viser file of what all see
            attach_record_button(self, self._server, self.gui_record)


def stats_markdown(s, st) -> str:
    """The stats table: loop stats ``s`` (:class:`LoopStats`), stream stats ``st``."""
    return (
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
