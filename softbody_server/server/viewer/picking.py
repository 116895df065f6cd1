"""Clicks and drags on the body: which particles they select, and the command they send.

The selection rules are pure functions (:func:`pick_particles`, :func:`nearest_selection`); the
:class:`ClickTools` mixin of the viewer applies the click tool (push, pull, cut) to them.
"""

from __future__ import annotations

import collections
import math
import threading

import numpy as np

from softbody_server.geometry.rays import first_hit
from softbody_server.runtime import commands
from softbody_server.runtime.push import (  # noqa: F401  (re-exported: the viewer's names)
    CLICK_FORCE_SECONDS,
    DENT_TARGET,
    PATCH_STIFFNESS,
    SLIDER_RANGE,
    nice,
    patch_count,
    push_strength,
    strength_slider,
)


def pick_particles(
    positions: np.ndarray,
    alive: np.ndarray,
    origin,
    direction,
    *,
    hit_radius: float,
    radius: float,
    blocked: float = math.inf,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Particles near the first hit of a ray, like the thesis's rectangle around the cursor.

    The first hit is, among the alive particles within ``hit_radius`` [m] of the ray and in
    front of ``blocked``, the one closest to the ray in the layer nearest the camera (half a
    ``hit_radius`` deep); the selection is every alive particle within ``radius`` [m] of it.

    Args:
        positions: ``(P, 3)`` particle positions [m].
        alive: ``(P,) bool``.
        origin, direction: the ray (world frame; direction need not be unit).
        blocked: [m] the distance along the ray of its first obstacle hit
            (:func:`ray_obstacles`): particles behind it are hidden.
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
    ok = alive & (t > 0) & (t < blocked) & (dist2 <= hit_radius * hit_radius)
    if not ok.any():
        return np.zeros(0, np.int64), None
    candidates = np.flatnonzero(ok)
    # The nearest layer along the ray, then the particle in it closest to the ray.
    front = candidates[t[candidates] <= t[candidates].min() + 0.5 * hit_radius]
    first = front[np.argmin(dist2[front])]
    hit = np.asarray(positions[first], np.float64)
    near = alive & (np.sum((positions - hit) ** 2, axis=1) <= radius * radius)
    return np.flatnonzero(near), hit


def ray_obstacles(vertices, faces, origin, direction) -> float:
    """[m] the distance along a ray (``direction`` need not be unit) to its first hit of the
    triangles ``vertices (N, 3)``, ``faces (M, 3)`` (the obstacles as drawn); inf when it
    misses them (:func:`geometry.rays.first_hit`)."""
    return first_hit(vertices, faces, origin, direction)


def direction_from_angles(xz_deg: float, yz_deg: float) -> np.ndarray:
    """Unit force direction: ``xz_deg`` turns it in the XZ plane (0 = +x, 90 = +z), ``yz_deg``
    tilts it out of that plane in the YZ plane (+90 = straight up, -90 = straight down)."""
    a, b = math.radians(xz_deg), math.radians(yz_deg)
    return np.array([math.cos(b) * math.cos(a), math.sin(b), math.cos(b) * math.sin(a)])


def nearest_selection(
    positions: np.ndarray, alive: np.ndarray, point, *, hit_radius: float, radius: float
) -> tuple[np.ndarray, np.ndarray | None]:
    """A drag's grab point: the alive particles within ``radius`` [m] of the alive particle
    nearest to ``point``, if that one is within ``2 * hit_radius``; else nothing."""
    live = np.flatnonzero(alive)
    if len(live) == 0:
        return np.zeros(0, np.int64), None
    d2 = np.sum((positions[live] - np.asarray(point, np.float32)) ** 2, axis=1)
    nearest = live[np.argmin(d2)]
    if d2.min() > (2 * hit_radius) ** 2:
        return np.zeros(0, np.int64), None
    hit = np.asarray(positions[nearest], np.float64)
    near = alive & (np.sum((positions - hit) ** 2, axis=1) <= radius * radius)
    return np.flatnonzero(near), hit


class ClickTools:
    """Mixed into :class:`~softbody_server.server.viewer.app.ViewerApp`: needs its ``panel``,
    ``loop``, ``subscription``, ``_frame``, ``_report`` and the ``gui_*`` controls."""

    _click_token = 0
    #: simulated times of pushes applied and not yet handed to the skinned meshes (newest)
    pushes: collections.deque
    last_pick: tuple | None = None  # (tool, indices, hit, ray direction)

    def body_strength(self) -> float:
        """The push strength set from the current body (:func:`push_strength`, through
        :func:`runtime.wire.body_push_strength`, which the native clients get) [N/particle];
        the simulation's ``force_strength`` without a body."""
        from softbody_server.runtime.wire import body_push_strength

        topo, params = self.loop.topology, self.loop.params
        if topo is None or len(topo.rest_positions) == 0:
            return float(params["force_strength"])
        return body_push_strength(topo, params)

    def _set_body_strength(self, client=None) -> None:
        """Strength sliders and the simulation's ``force_strength`` and ``global_strength``
        from the current body: their defaults and ranges (a new body gets its own)."""
        from softbody_server.runtime.push import GLOBAL_SLIDER_RANGE
        from softbody_server.runtime.wire import body_global_strength

        values = {}
        for name, handle, s, span in (
            ("force_strength", self.gui_strength, self.body_strength(), SLIDER_RANGE),
            ("global_strength", self.gui_global_strength, body_global_strength(self.loop.params),
             GLOBAL_SLIDER_RANGE),
        ):  # fmt: skip
            limits = strength_slider(s, span)
            handle.min, handle.max, handle.step = limits["min"], limits["max"], limits["step"]
            self.panel.set_quietly(handle, limits["initial_value"])
            values[name] = float(handle.value)
        self._report(self.loop.send(commands.SetParams(values)), client, "force strength")

    def _latest_positions(self) -> tuple[np.ndarray, np.ndarray] | None:
        frame = self._frame or self.subscription.latest()
        if frame is None or frame.positions is None:
            return None
        return frame.positions, frame.topology.alive

    def _hit_radius(self) -> float:
        topo = self.loop.topology
        cell = topo.cell_size if topo is not None and topo.cell_size > 0 else 0.05
        return max(cell, 1e-3)

    def _obstacle_hit(self, origin, direction) -> float:
        """[m] along the ray to the first obstacle as the frames draw it (inf: none)."""
        frame = self._frame or self.subscription.latest()
        topo = frame.topology if frame is not None else None
        if topo is None or len(topo.obstacle_faces) == 0:
            return math.inf
        verts = np.asarray(topo.obstacle_vertices, np.float64)
        if frame.obstacle_offsets is not None:
            verts = verts + np.asarray(frame.obstacle_offsets, np.float64)[topo.obstacle_owner]
        return ray_obstacles(verts, topo.obstacle_faces, origin, direction)

    def pick(self, origin, direction) -> tuple[np.ndarray, np.ndarray | None]:
        """Particles a ray selects (first hit in front of the obstacles + the GUI's pick
        radius)."""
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
            radius=float(self.panel.value(self.gui_radius)),
            blocked=self._obstacle_hit(origin, direction),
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
            radius = float(self.panel.value(self.gui_radius))
            indices, hit = nearest_selection(
                *latest, point, hit_radius=self._hit_radius(), radius=radius
            )
        return self._apply(indices, hit, direction, tool=tool, client=client, hold=hold)

    def _apply(self, indices, hit, direction, *, tool, client, hold):
        tool = tool or self.panel.value(self.gui_tool)
        self.last_pick = (tool, indices, hit, np.asarray(direction, np.float64))
        if hit is None or len(indices) == 0:
            return indices
        if tool == "cut":
            self._report(self.loop.send(commands.Cut(indices)), client, "cut")
            return indices
        sign = 1.0 if tool == "push" else -1.0
        self._click_token += 1
        token = self._click_token
        push = commands.local_force(
            indices, sign * np.asarray(direction, np.float64), self._force_strength()
        )
        self._report(self.loop.send(push), client, tool)
        # run right after the push (commands run in order): its simulated time marks the first
        # frame with the push, which the skinned mesh sends as bones, not as a key frame
        self.loop.submit(lambda sim: float(sim.time)).add_done_callback(self._pushed_at)
        duration = CLICK_FORCE_SECONDS if hold is None else hold
        if math.isfinite(duration):
            timer = threading.Timer(duration, self._release_if, args=(token,))
            timer.daemon = True
            timer.start()
        return indices

    def _pushed_at(self, future) -> None:
        """A push was applied at simulated time ``future.result()`` (on the simulation thread:
        no lock taken here); the streamer hands it to the skinned meshes
        (:meth:`~.stream.SceneStreamer.take_push`)."""
        if future.exception() is None:
            self.pushes.append(float(future.result()))

    def _release_if(self, token: int) -> None:
        if token == self._click_token:
            self.loop.send(commands.ClearLocalForce())

    def release(self) -> None:
        """End a held push/pull."""
        self._click_token += 1
        self.loop.send(commands.ClearLocalForce())

    def _on_scene_click(self, event) -> None:
        if event.ray_origin is None or event.ray_direction is None:
            return
        self.panel.run(
            event.client,
            "click",
            lambda: self.apply_ray(event.ray_origin, event.ray_direction, client=event.client),
        )

    async def _on_node_drag(self, event) -> None:
        """Drag on the body: grab the particles under the press and pull them towards the
        point under the cursor (:meth:`grab`, :meth:`move_grab`) until the button is released.

        ``async`` (with no ``await``): viser then runs the phases in order on its event loop
        (its thread pool may run a sync callback's ``update`` or ``end`` before ``start``)."""
        self.panel.run(event.client, "drag", lambda: self._drag(event))

    def _drag(self, event) -> None:
        self.drag_phases.append(event.phase)
        if event.phase == "end":
            self.end_grab()
            return
        if self.panel.value(self.gui_tool) == "cut":
            return
        # viser: start_position is the grab point on the body, end_position the pointer on the
        # camera-facing plane through it (both in world coordinates).
        target = np.asarray(event.end_position, np.float64)
        if event.phase == "start":
            self.grab(event.start_position, target, client=event.client)
        else:
            self.move_grab(target)

    # ------------------------------------------------------------------------ grab and drag
    _grab: _GrabDriver | None = None

    def grab(self, point, target=None, *, client=None) -> np.ndarray:
        """Grab the particles within the pick radius of the alive particle nearest to
        ``point`` (if within 2 cells) and pull them towards ``target`` (default: ``point``) by
        the damped spring of :class:`~softbody_server.runtime.commands.Grab`, re-applied every
        frame until :meth:`end_grab`. Returns the grabbed indices (empty: nothing grabbed)."""
        self.end_grab(clear=False)
        latest = self._latest_positions()
        indices, hit = np.zeros(0, np.int64), None
        if latest is not None:
            radius = float(self.panel.value(self.gui_radius))
            indices, hit = nearest_selection(
                *latest, point, hit_radius=self._hit_radius(), radius=radius
            )
        self.last_pick = ("grab", indices, hit, np.zeros(3))
        if hit is None or len(indices) == 0:
            return indices
        target = np.asarray(point if target is None else target, np.float64)
        self._click_token += 1  # a pending click release must not end the grab
        period = float(self.loop.params.get("dt", 0.01))
        driver = _GrabDriver(self.loop, indices, target, period, self._report, client)
        self._grab = driver
        driver.start()
        return indices

    def move_grab(self, target) -> None:
        """Move the current grab's target point [m] (the cursor moved)."""
        if self._grab is not None:
            self._grab.target = np.asarray(target, np.float64)

    def end_grab(self, *, clear: bool = True) -> None:
        """Let go: the grab's spring ends (mouse-up)."""
        driver, self._grab = self._grab, None
        if driver is not None:
            driver.stop()
            clear = True
        if clear:
            self.release()


class _GrabDriver(threading.Thread):
    """Sends :class:`~softbody_server.runtime.commands.Grab` once per frame period while a drag
    lasts (the spring's force is computed from the state each time); never more than one
    waiting in the loop's queue."""

    def __init__(self, loop, indices, target, period: float, report, client) -> None:
        super().__init__(name="softbody-grab", daemon=True)
        self.loop, self.indices, self.target = loop, indices, target
        self.period, self.report, self.client = max(period, 1e-3), report, client
        self.sent = 0
        self._stopped = threading.Event()
        self._pending = None

    def run(self) -> None:
        while not self._stopped.is_set():
            if self._pending is None or self._pending.done():
                self._pending = self.report(
                    self.loop.send(commands.Grab(self.indices, self.target)), self.client, "grab"
                )
                self.sent += 1
            self._stopped.wait(self.period)

    def stop(self) -> None:
        self._stopped.set()
        self.join(1.0)
