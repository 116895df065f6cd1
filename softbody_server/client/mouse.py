"""The native client's mouse tools (a mixin of :class:`~softbody_server.client.app.ClientApp`):
picking by OpenGL selection, push / pull along the view direction, cut, and grab and drag with
the right button (a damped spring toward the point under the cursor, on the server)."""

from __future__ import annotations

import numpy as np


class MouseTools:
    """Uses the app's ``window``, ``cursor``, ``size``, ``view_size``, ``camera``,
    ``renderer``, ``source``, ``controls``, ``picked`` and ``grabbed``."""

    def _cursor_pixels(self) -> tuple[float, float]:
        import glfw

        ww, wh = glfw.get_window_size(self.window)
        fw, fh = self.size
        return self.cursor[0] * fw / max(ww, 1), self.cursor[1] * fh / max(wh, 1)

    def pick(self) -> np.ndarray:
        """Particles under the cursor, by OpenGL selection (nearest first)."""
        frame = self.source.frame
        if frame is None or frame.positions is None:
            return np.zeros(0, np.int32)
        x, y = self._cursor_pixels()
        w, h = self.view_size
        s = self.controls.pick_size
        self.picked = self.renderer.pick(x, y, frame.positions, self.camera, w, h, size=(s, s))
        return self.picked

    def push(self, sign: float) -> None:
        """Key F (+1) / G (-1): local force along ± the view direction on the picked
        particles."""
        picked = self.pick()
        if len(picked):
            self.source.local_force(
                picked, sign * self.camera.view_direction, self.controls.strength
            )

    def cut(self) -> None:
        picked = self.pick()
        if len(picked):
            self.source.cut(picked)

    # -- grab and drag (right mouse button) ----------------------------------------------
    def cursor_point(self, depth: float) -> np.ndarray:
        """The point under the cursor at ``depth`` [m] along the view direction from the eye
        (on the camera-facing plane at that depth)."""
        w, h = self.size
        x, y = self._cursor_pixels()
        cam = self.camera
        inverse = np.linalg.inv(cam.projection(w / max(h, 1)) @ cam.view())
        ndc = np.array([2.0 * x / max(w, 1) - 1.0, 1.0 - 2.0 * y / max(h, 1)])
        ends = [inverse @ np.array([ndc[0], ndc[1], z, 1.0]) for z in (-1.0, 1.0)]
        near, far = (e[:3] / e[3] for e in ends)
        ray = far - near
        eye, view = cam.eye, cam.view_direction
        t = (depth - (near - eye) @ view) / max(float(ray @ view), 1e-12)
        return near + t * ray

    def start_grab(self) -> np.ndarray:
        """Grab the particles under the cursor (mouse press); returns them."""
        picked = self.pick()
        frame = self.source.frame
        if len(picked) == 0 or frame is None:
            self.grabbed = None
            return picked
        centre = np.asarray(frame.positions, np.float64)[picked].mean(axis=0)
        depth = float((centre - self.camera.eye) @ self.camera.view_direction)
        self.grabbed = (np.asarray(picked, np.int32), depth)
        self.drag_grab()
        return picked

    def drag_grab(self) -> None:
        """Once per drawn frame while grabbing: the spring's target follows the cursor."""
        if self.grabbed is not None:
            indices, depth = self.grabbed
            self.source.grab(indices, self.cursor_point(depth))

    def end_grab(self) -> None:
        """Mouse-up: let go."""
        if self.grabbed is not None:
            self.grabbed = None
            self.source.clear_local_force()
