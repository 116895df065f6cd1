"""The client's camera: an orbit around a look-at point, matrices computed in numpy.

The same matrices are loaded into OpenGL (``glLoadMatrixf``) and used by :meth:`Camera.project`,
so a test can compute where a particle lands on screen exactly as the renderer draws it. Matrices
are ``(4, 4) float64`` in the usual column-vector convention (``clip = P @ V @ [x, y, z, 1]``);
OpenGL wants them column-major, i.e. ``M.T`` in numpy's row-major memory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """The view matrix of gluLookAt, ``(4,4) float64``."""
    f = np.asarray(target, float) - np.asarray(eye, float)
    f /= np.linalg.norm(f)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    m = np.identity(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -m[:3, :3] @ np.asarray(eye, float)
    return m


def perspective(fovy_deg: float, aspect: float, near: float, far: float) -> np.ndarray:
    """The projection matrix of gluPerspective, ``(4,4) float64``."""
    f = 1.0 / math.tan(math.radians(fovy_deg) / 2.0)
    m = np.zeros((4, 4))
    m[0, 0] = f / aspect
    m[1, 1] = f
    m[2, 2] = (far + near) / (near - far)
    m[2, 3] = 2.0 * far * near / (near - far)
    m[3, 2] = -1.0
    return m


@dataclass
class Camera:
    """Orbit camera: ``target`` [m] looked at from ``distance`` [m] at ``yaw``/``pitch`` [rad]
    (yaw about +y, pitch up from the xz plane). y is up."""

    target: np.ndarray = field(default_factory=lambda: np.array([0.5, 0.45, 0.5]))
    distance: float = 2.2
    yaw: float = math.radians(30.0)
    pitch: float = math.radians(20.0)
    fovy: float = 45.0
    near: float = 0.05
    far: float = 50.0

    @property
    def eye(self) -> np.ndarray:
        """Camera position [m], ``(3,) float64``."""
        cp = math.cos(self.pitch)
        offset = np.array([cp * math.sin(self.yaw), math.sin(self.pitch), cp * math.cos(self.yaw)])
        return self.target + self.distance * offset

    @property
    def view_direction(self) -> np.ndarray:
        """Unit vector from the eye to the look-at point (the push direction of key F)."""
        d = self.target - self.eye
        return d / np.linalg.norm(d)

    def view(self) -> np.ndarray:
        return look_at(self.eye, self.target, np.array([0.0, 1.0, 0.0]))

    def projection(self, aspect: float) -> np.ndarray:
        return perspective(self.fovy, aspect, self.near, self.far)

    def project(self, points: np.ndarray, width: int, height: int) -> np.ndarray:
        """Window coordinates of ``points (n,3)`` [m]: ``(n,2)`` pixels with the origin at the
        window's top-left (glfw's cursor convention; OpenGL's y is flipped)."""
        p = np.c_[np.asarray(points, float), np.ones(len(points))]
        clip = p @ (self.projection(width / height) @ self.view()).T
        ndc = clip[:, :3] / clip[:, 3:4]
        x = (ndc[:, 0] + 1.0) * 0.5 * width
        y_gl = (ndc[:, 1] + 1.0) * 0.5 * height
        return np.c_[x, height - y_gl]

    # --- moves (keys W/A/S/D, mouse drag, scroll) ------------------------------------------
    def orbit(self, dx_pixels: float, dy_pixels: float) -> None:
        self.yaw -= dx_pixels * 0.01
        self.pitch = float(np.clip(self.pitch + dy_pixels * 0.01, -1.5, 1.5))

    def move(self, forward: float, right: float) -> None:
        """W/S: towards/away from the look-at point; A/D: sideways (moves the target too) [m]."""
        if forward:
            self.distance = max(0.1, self.distance - forward)
        if right:
            side = np.cross(self.view_direction, [0.0, 1.0, 0.0])
            side /= np.linalg.norm(side)
            self.target = self.target + right * side

    def frame_bounds(self, lo: np.ndarray, hi: np.ndarray) -> None:
        """Look at the centre of the box ``[lo, hi]`` from a distance that shows all of it."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        self.target = (lo + hi) / 2.0
        radius = max(float(np.linalg.norm(hi - lo)) / 2.0, 1e-3)
        self.distance = radius / math.sin(math.radians(self.fovy) / 2.0) * 1.1
