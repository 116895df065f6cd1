"""The viewer's external-force controls: the global force toggle and the held-key pulses."""

from __future__ import annotations

import threading
import time

import numpy as np

from softbody_server.runtime import commands
from softbody_server.server.viewer.picking import direction_from_angles

PULSE_SECONDS = 0.35
"""A pulse (G / X / Y, or its button) lasts this long [s] after its latest trigger."""

HOLD_HZ = 10.0
"""A held button re-arms its pulse this often (viser's ``on_hold``): every 0.1 s, well before
the 0.35 s pulse runs out, so the force has no gap while the button is down."""

KEY_FIRST_SECONDS = 0.8
"""A key's first press lasts this long [s]: a held key re-arms its pulse on every key repeat
(about 30 a second), but the first repeat comes only after the system's repeat delay (X11's
default 660 ms, Windows' 500 ms), longer than a pulse; this covers it, so holding a key is
continuous too. Browsers send no key-release events to viser, so a pulse always ends by
expiring."""


class ForcePanel:
    """Mixed into :class:`~softbody_server.server.viewer.app.ViewerApp`: needs its ``panel``,
    ``loop``, ``_lock`` and ``_report``."""

    _pulses: dict  # kind -> when its pulse ends (time.monotonic)
    _applied_force: np.ndarray = np.zeros(3)  # the global force last sent
    _pulse_timer: threading.Timer | None = None

    def _wire_forces(self) -> None:
        panel = self.panel
        self._pulses = {}
        self.force_commands = {}  # kind -> viser command (its hotkey)
        for cmd, key in (("global", "G"), ("press", "X"), ("lift", "Y")):
            handle = panel.gui.add_command(f"Force: {cmd}", hotkey=key)
            self.force_commands[cmd] = handle
            handle.on_trigger(
                lambda event, cmd=cmd: panel.run(
                    event.client, "force", lambda: self._pulse(cmd, first=KEY_FIRST_SECONDS)
                )
            )
        for handle, kind in (
            (panel.gui_pulse, "global"),
            (panel.gui_press, "press"),
            (panel.gui_lift, "lift"),
        ):
            panel.on(handle, lambda client, value, kind=kind: self._pulse(kind), what="force")
            handle.on_hold(
                lambda event, kind=kind: panel.run(
                    event.client, "force", lambda: self._pulse(kind)
                ),
                callback_hz=HOLD_HZ,
            )
        for handle in (panel.gui_global, panel.gui_xz, panel.gui_yz):
            panel.on(handle, lambda client, value: self._apply_global_force(client), what="force")

    def _force_strength(self) -> float:
        """The shared ``force_strength`` [N per particle]: the strength slider's, or what a
        native client set (every viewer pushes with the same)."""
        return float(
            self.loop.params.get("force_strength", self.panel.value(self.panel.gui_strength))
        )

    def _global_strength(self) -> float:
        """The shared ``global_strength`` [N per particle] of the global force and the pulses:
        the global force slider's, or what a native client set (not the push strength: that is
        set for a dent of the picked particles and would throw the whole body away)."""
        slider = self.panel.value(self.panel.gui_global_strength)
        return float(self.loop.params.get("global_strength", slider))

    def _direction(self) -> np.ndarray:
        value = self.panel.value
        return direction_from_angles(value(self.panel.gui_xz), value(self.panel.gui_yz))

    def _pulse_vector(self, kind: str) -> np.ndarray:
        """A pulse's force at the current global strength (so moving the slider while a pulse
        or the toggle is on changes the force at once)."""
        s = self._global_strength()
        if kind == "global":
            return s * self._direction()
        return np.array([0.0, -s if kind == "press" else s, 0.0])

    def _total_global_force(self) -> np.ndarray:
        now = time.monotonic()
        total = np.zeros(3)
        if self.panel.value(self.panel.gui_global):
            total += self._pulse_vector("global")
        for kind, until in self._pulses.items():
            if until > now:
                total += self._pulse_vector(kind)
        return total

    def _apply_global_force(self, client=None) -> None:
        total = self._total_global_force()
        self._applied_force = total
        self._report(self.loop.send(commands.SetGlobalForce(total)), client, "force")

    def _follow_global_strength(self) -> None:
        """Re-send the global force when its strength changed (this GUI's slider, a native
        client's panel or keys) while the toggle or a pulse is on."""
        if not np.array_equal(self._total_global_force(), self._applied_force):
            self._apply_global_force()

    def _pulse(self, kind: str, *, first: float = PULSE_SECONDS) -> None:
        """A force that lasts :data:`PULSE_SECONDS` after its latest trigger (``first`` [s]
        when no pulse of this kind is on: a key's first press)."""
        now = time.monotonic()
        with self._lock:
            current = self._pulses.get(kind)
            running = current is not None and current > now
            until = now + (PULSE_SECONDS if running else max(first, PULSE_SECONDS))
            if running:
                until = max(until, current)
            self._pulses[kind] = until
            self._arm_expiry()
        self._follow_global_strength()  # a re-armed pulse: its force is on already

    def _arm_expiry(self) -> None:
        """(Under the lock) a timer for the earliest pulse end."""
        if self._pulse_timer is not None:
            self._pulse_timer.cancel()
            self._pulse_timer = None
        if self._pulses:
            wait = min(self._pulses.values()) - time.monotonic()
            self._pulse_timer = threading.Timer(max(wait, 0.0) + 0.005, self._expire_pulses)
            self._pulse_timer.daemon = True
            self._pulse_timer.start()

    def _expire_pulses(self) -> None:
        now = time.monotonic()
        with self._lock:
            self._pulses = {k: u for k, u in self._pulses.items() if u > now}
            self._arm_expiry()
        self._apply_global_force()
