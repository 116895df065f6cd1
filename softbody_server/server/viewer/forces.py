"""The viewer's external-force controls: the global force toggle and the held-key pulses."""

from __future__ import annotations

import threading
import time

import numpy as np

from softbody_server.runtime import commands
from softbody_server.server.viewer.picking import direction_from_angles

PULSE_SECONDS = 0.35
"""A pulse (G / X / Y, or its button) lasts this long [s]; key repeat keeps extending it."""


class ForcePanel:
    """Mixed into :class:`~softbody_server.server.viewer.app.ViewerApp`: needs its ``panel``,
    ``loop``, ``_lock`` and ``_report``."""

    _pulses: dict
    _pulse_timer: threading.Timer | None = None

    def _wire_forces(self) -> None:
        panel = self.panel
        self._pulses = {}
        for cmd, key in (("global", "G"), ("press", "X"), ("lift", "Y")):
            handle = panel.gui.add_command(f"Force: {cmd}", hotkey=key)
            handle.on_trigger(
                lambda event, cmd=cmd: panel.run(event.client, "force", lambda: self._pulse(cmd))
            )
        for handle, kind in (
            (panel.gui_pulse, "global"),
            (panel.gui_press, "press"),
            (panel.gui_lift, "lift"),
        ):
            panel.on(handle, lambda client, value, kind=kind: self._pulse(kind), what="force")
        for handle in (panel.gui_global, panel.gui_xz, panel.gui_yz):
            panel.on(handle, lambda client, value: self._apply_global_force(client), what="force")

    def _force_strength(self) -> float:
        return float(self.panel.value(self.panel.gui_strength))

    def _direction(self) -> np.ndarray:
        value = self.panel.value
        return direction_from_angles(value(self.panel.gui_xz), value(self.panel.gui_yz))

    def _total_global_force(self) -> np.ndarray:
        now = time.monotonic()
        total = np.zeros(3)
        if self.panel.value(self.panel.gui_global):
            total += self._force_strength() * self._direction()
        for vec, until in self._pulses.values():
            if until > now:
                total += vec
        return total

    def _apply_global_force(self, client=None) -> None:
        force = commands.SetGlobalForce(self._total_global_force())
        self._report(self.loop.send(force), client, "force")

    def _pulse(self, kind: str) -> None:
        """A force that lasts :data:`PULSE_SECONDS`; key repeat keeps extending it (≈ hold)."""
        s = self._force_strength()
        if kind == "global":
            vec = s * self._direction()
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
