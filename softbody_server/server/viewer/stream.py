"""The streamer thread: newest frame -> viser scene nodes, and the stats panel."""

from __future__ import annotations

import dataclasses
import logging
import math
import socket
import time
from collections.abc import Callable

import numpy as np

from softbody_server.runtime.frames import Frame, Topology
from softbody_server.server.viewer.panel import stats_markdown

log = logging.getLogger("softbody.server")


#: [ms] step time the grid slider's maximum aims for: half the 10 ms frame (the rest serves the
#: viewers: about 9 ms of server CPU per frame for 4 clients, README's benchmarks)
GRID_BUDGET_MS = 5.0
#: the fitted maximum stays within these (the schema's resolution range goes to 1000)
GRID_LIMITS = (12, 64)
#: [bytes] unsent data the kernel may hold for one browser's socket (``TCP_NOTSENT_LOWAT``):
#: beyond it viser's sender waits, and newer frames replace the ones it has not sent, so a
#: browser on a slow link skips frames instead of seeing them later and later
NOTSENT_LOWAT = 32 * 1024
#: [s] a parameter this GUI changed lately is not overwritten by :meth:`_follow_params`
FOLLOW_QUIET = 1.0
_TCP_NOTSENT_LOWAT = getattr(socket, "TCP_NOTSENT_LOWAT", 25)  # Linux's number


def grid_cap(resolution: int, step_ms: float, budget_ms: float = GRID_BUDGET_MS,
             limits: tuple[int, int] = GRID_LIMITS) -> int:  # fmt: skip
    """The largest grid predicted to step within ``budget_ms`` [ms], from a body at
    ``resolution`` that measured ``step_ms`` [ms] per frame (issue 15).

    A lattice body's springs grow as the cube of its grid and the auto substep count does not
    depend on the grid (it follows the material), so a frame costs about ``c r^3`` and the cap is
    ``r (budget / step)^(1/3)``, rounded down. Counting all of the measured time, the fixed
    per-frame part too, as per-spring cost makes the prediction upward pessimistic. The result
    stays within ``limits`` and never goes below ``resolution`` (the slider must contain the
    running grid)."""
    lo, hi = limits
    fit = int(resolution * (budget_ms / step_ms) ** (1.0 / 3.0) + 1e-9)
    return max(min(fit, hi), int(resolution), lo)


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


def body_rows(topology: Topology | None) -> str:
    """The stats table's row of per-body particle counts (alive), for a multi-body scene."""
    counts = topology.body_particles if topology is not None else ()
    if len(counts) < 2:
        return ""
    return f"| particles per body | {' / '.join(str(n) for n in counts)} |\n"


class SceneStreamer:
    """Mixed into :class:`~softbody_server.server.viewer.app.ViewerApp`: needs its ``server``,
    ``loop``, ``subscription``, ``views``, ``panel`` and ``_lock``."""

    def _stream(self) -> None:
        window_start = time.perf_counter()
        frames, cpu, payload = 0, [], []
        while not self._stop.is_set():
            frame = self.subscription.wait(timeout=0.25)
            now = time.perf_counter()
            if frame is not None:
                self._frame = frame
                if self.server.get_clients():
                    c0 = time.thread_time()
                    try:
                        payload.append(self._apply_frame(frame))
                    except Exception:
                        log.exception("could not apply a frame to the viser scene")
                        payload.append(0)
                    cpu.append(1e3 * (time.thread_time() - c0))
                    frames += 1
            span = now - window_start
            if span >= 0.5:
                self.stream = StreamStats(
                    fps=frames / span,
                    cpu_ms=float(np.median(cpu)) if cpu else 0.0,
                    bytes_per_frame=float(np.median(payload)) if payload else 0.0,
                    frames=self.stream.frames + frames,
                    clients=len(self.server.get_clients()),
                )
                window_start, frames, cpu, payload = now, 0, [], []
                self._limit_unsent()
                try:
                    self._update_stats_gui()
                except Exception:
                    log.exception("could not update the stats panel")

    def _limit_unsent(self) -> None:
        """Cap the kernel's unsent bytes on every browser's socket (:data:`NOTSENT_LOWAT`):
        without it a slow link queues megabytes (seconds of frames) in the kernel."""
        tuned = self.__dict__.setdefault("_tuned_sockets", set())
        live = getattr(getattr(self.server, "_websock_server", None), "_live_connections", {})
        for client_id, connection in list(live.items()):
            if client_id in tuned:
                continue
            tuned.add(client_id)
            sock = connection.transport.get_extra_info("socket") if connection.transport else None
            if sock is None or sock.family not in (socket.AF_INET, socket.AF_INET6):
                continue
            try:
                sock.setsockopt(socket.IPPROTO_TCP, _TCP_NOTSENT_LOWAT, NOTSENT_LOWAT)
            except OSError:  # not Linux: the kernel's own buffering
                log.debug("TCP_NOTSENT_LOWAT not available", exc_info=True)

    def _update_stats_gui(self) -> None:
        s = self.loop.stats
        events = s.events
        if len(events) < self._watchdog_seen:
            self._watchdog_seen = 0  # a reset or reload cleared them
        for event in events[self._watchdog_seen :]:
            self._notify(None, "Watchdog", f"{event} (simulation paused; press Reset)")
        self._watchdog_seen = len(events)
        # Show a pause the loop changed (the watchdog, a native client), and only then: copying
        # it every window put back a click on Pause that the loop had not acted on yet.
        if bool(s.paused) != self.__dict__.get("_seen_paused"):
            self._seen_paused = bool(s.paused)
            self.panel.set_quietly(self.gui_pause, s.paused)
        self._follow_params()
        self._fit_grid_slider(s)
        self.gui_stats.content = stats_markdown(s, self.stream) + body_rows(self.loop.topology)
        history = self.loop.history()[-300:]
        if len(history) >= 2:
            h = np.asarray(history, np.float64)
            h = h[np.isfinite(h[:, 2])]
            if len(h) >= 2:
                self.gui_plot.data = (h[:, 0], h[:, 1], h[:, 2])

    def _shared_controls(self) -> list[tuple[str, object, Callable]]:
        """``(parameter, control, parameter value -> control value)`` of the Physics folder."""
        same = lambda v: v  # noqa: E731
        rows = [
            ("stiffness", self.gui_k, float),
            ("damping", self.gui_b, float),
            ("particle_mass", self.gui_mass, float),
            ("force_strength", self.gui_strength, float),
            ("global_strength", self.gui_global_strength, float),
            ("gravity", self.gui_gravity, lambda g: float(np.asarray(g)[1])),
            ("neighbours", self.gui_neighbours, lambda n: str(int(n))),
            ("integrator", self.gui_integrator, str),
            ("volume", self.gui_volume, bool),
        ]
        for name, handle in self.panel.gui_more.items():
            kind = type(handle.value)
            rows.append((name, handle, kind if kind in (bool, str, int, float) else same))
        return rows

    def _follow_params(self) -> None:
        """Show in the shared Physics controls what another viewer changed (a native client's
        panel or keys, a script): each control whose parameter changed since the last look,
        unless this GUI changed it within :data:`FOLLOW_QUIET` s (a slider being dragged here
        is not pulled back to a value it sent a moment ago)."""
        params = dict(self.loop.params)
        seen, self._seen_params = self._seen_params, params
        if params.get("global_strength") != seen.get("global_strength"):
            self._follow_global_strength()  # set elsewhere while the global force is on
        now = time.monotonic()
        for name, handle, shown in self._shared_controls():
            if name not in params or params[name] == seen.get(name):
                continue
            if now - self.param_touched.get(name, -math.inf) < FOLLOW_QUIET:
                continue
            value = shown(params[name])
            if isinstance(value, float) and getattr(handle, "max", None) is not None:
                handle.max = max(handle.max, value)  # a value set elsewhere beyond the range
            self.panel.set_quietly(handle, value)

    def _fit_grid_slider(self, s) -> None:
        """The grid slider's maximum from the measured cost (:func:`grid_cap` of the running
        body's median step time ``s.step_ms``), refitted with every stats window while the body
        moves (a paused or resting body is not stepped, so it measures nothing). The server
        refuses values above it like any out-of-range value; a grid already chosen above a
        lower new maximum is brought down to it (it is applied only by Reload)."""
        r = int(getattr(self, "built_resolution", 0) or 0)
        if s.paused or s.at_rest or s.step_ms <= 0 or r <= 0:
            return
        fit = grid_cap(r, s.step_ms)
        handle = self.gui_grid
        if abs(fit - handle.max) >= 2:  # not on every wobble of the median
            if handle.value > fit:
                self.panel.set_quietly(handle, fit)
            handle.max = fit

    def _apply_frame(self, frame: Frame) -> int:
        """Write one frame into the browsers' views (each atomically; :mod:`.views`): one
        broadcast set of nodes while they all show the same, else each browser's own. Returns
        the array bytes handed over for one browser (the largest)."""
        with self._lock:
            views = list(self.views.values())
            self.take_push([self.shared_view, *views])
            shared = len({v.key for v in views}) <= 1
            targets = [self.shared_view] if shared else views
            for view in views if shared else [self.shared_view]:
                if view.shown:
                    view.remove()
            if shared and views:
                self.shared_view.show_like(views[0])
            nbytes = 0
            for view in targets:
                atomic = view.client.atomic if view.client is not None else self.server.atomic
                try:
                    sent = view.apply(frame, atomic)
                except Exception:  # a frame the nodes could not take: retry with another
                    log.warning("could not apply a frame to a view", exc_info=True)
                    sent = None
                if sent is None:  # a frame made before this view's outputs: another, even at rest
                    self._refresh()
                    continue
                nbytes = max(nbytes, sent)
            # obstacles look the same in every view: one broadcast set of nodes
            if len(frame.topology.obstacle_owner) or self.obstacle_nodes.handles:
                with self.server.atomic():
                    nbytes += self.obstacle_nodes.apply(frame)
            self._applied_time = frame.sim_time
        # out now, not at viser's next 1/60 s window (the click-to-frame time)
        self.server.flush()
        for view in targets:
            if view.client is not None:
                view.client.flush()
        return nbytes

    def take_push(self, views) -> None:
        """Hand a push just applied (``ClickTools.pushes``) to the views' skinned meshes: the
        first frame with it goes as bones (``SkinnedMeshNodes.boost_after``)."""
        try:
            pushed = self.pushes.popleft()
        except IndexError:
            return
        for view in views:
            for nodes in view.nodes.shown:
                if hasattr(nodes, "boost_after"):
                    nodes.boost_after(pushed)

    def node_names(self, client=None) -> list[str]:
        """Names of the body's scene nodes a browser is shown (default: the first browser)."""
        return [h.name for h in self.body_nodes(client)]

    def body_nodes(self, client=None) -> list:
        """The body's viser scene node handles a browser is shown (default: the first browser;
        tests read their arrays)."""
        with self._lock:
            view = self.view(client)
            if view is None or not view.shown:
                view = self.shared_view  # every browser shows the same: the broadcast nodes
            return view.nodes.handles()

    def drag_node_names(self, client=None) -> list[str]:
        """Names of the body's nodes a browser can drag (its drag messages name one)."""
        with self._lock:
            view = self.view(client)
            if view is None or not view.shown:
                view = self.shared_view
            shown = view.nodes.shown  # the skinned mesh's hull, or the nodes themselves
            return [h.name for n in shown for h in getattr(n, "drag_handles", n.handles)]

    def applied_time(self) -> float:
        """Simulated time [s] of the last frame written into the scene (-1: none yet)."""
        return self._applied_time
