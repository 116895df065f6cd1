"""Helpers for tests that run a real Simulator + SimulationLoop behind a server, and the real
clients that talk to it (a raw viser websocket client, the native glfw client).

Imported as ``from live import ...`` (like ``conftest``; scripts put ``tests`` on ``sys.path``);
softbody_server is imported lazily so a test that never starts the viewer does not import viser.
"""

from __future__ import annotations

import asyncio
import os
import threading
import time
from contextlib import contextmanager

import numpy as np


@contextmanager
def native_server(resolution: int, token: str, **endpoint_options):
    """``(loop, endpoint)``: a cube of ``resolution`` cells without gravity (at rest: only the
    test's forces move it), stepped by a loop and served by a started native endpoint."""
    from softbody_server.physics.simulator import Simulator
    from softbody_server.runtime.builder import warm_up
    from softbody_server.runtime.loop import SimulationLoop
    from softbody_server.server.native import NativeEndpoint

    sim = Simulator.from_mesh("cube", resolution=resolution)
    sim.set_params(gravity=(0.0, 0.0, 0.0))
    warm_up(sim)  # a cold numba cache must not eat a test's push window
    loop = SimulationLoop(sim, log_every=0).start()
    endpoint = NativeEndpoint(loop, port=0, token=token, source="cube", **endpoint_options)
    endpoint.start()
    try:
        yield loop, endpoint
    finally:
        endpoint.stop()
        loop.stop()


@contextmanager
def viewer_server(source: str = "cube", resolution: int = 4, texture: str = "checker"):
    """``(app, loop)``: the viser viewer of ``source`` (a bundled mesh at ``resolution`` cells,
    or a scene such as ``"pile.toml"``, which sets its own), warmed up, its loop started."""
    from softbody_server.runtime.builder import default_builder, warm_up
    from softbody_server.runtime.loop import SimulationLoop
    from softbody_server.server.viewer import ViewerApp

    sim = default_builder(source, resolution=resolution)
    warm_up(sim)
    loop = SimulationLoop(sim, log_every=0)
    app = ViewerApp(loop, port=0, source=source, resolution=resolution, texture=texture)
    loop.start()
    try:
        yield app, loop
    finally:
        app.stop()
        loop.stop()


CAMERA = {
    "type": "ViewerCameraMessage",
    "wxyz": (1.0, 0.0, 0.0, 0.0),
    "position": (0.5, 0.9, 2.4),
    "fov": 1.0,
    "near": 0.01,
    "far": 100.0,
    "image_height": 480,
    "image_width": 640,
    "look_at": (0.5, 0.4, 0.5),
    "up_direction": (0.0, 1.0, 0.0),
}
"""What a browser reports first (its camera, looking at the 4-cell cube): that makes it a client."""


class ViserClient:
    """A websocket client speaking viser's protocol, in its own thread, as a browser would.

    It sends :attr:`camera` first (that makes it a client), then hands every batch of messages
    the server sends to :meth:`on_messages` (a subclass keeps what its test looks at; set its
    fields before calling ``super().__init__``). :meth:`send` sends any message."""

    camera = CAMERA

    def __init__(self, port: int, connect_timeout: float = 60.0):
        self.port = port
        self.ready = threading.Event()
        self._stop = False
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)
        self._thread.start()
        assert self.ready.wait(connect_timeout), "the viser client did not connect"

    def on_messages(self, messages: list[dict]) -> None:
        """One batch the server sent (on the client's thread)."""

    async def _main(self) -> None:
        import msgspec
        import viser
        import websockets
        import zstandard

        dctx = zstandard.ZstdDecompressor()
        self._aloop = asyncio.get_running_loop()
        async with websockets.connect(
            f"ws://127.0.0.1:{self.port}",
            subprotocols=[f"viser-v{viser.__version__}"],
            max_size=None,
        ) as ws:
            self._ws = ws
            await ws.send(msgspec.msgpack.encode(self.camera))
            self.ready.set()
            while not self._stop:
                try:
                    raw = await asyncio.wait_for(ws.recv(), 0.2)
                except TimeoutError:
                    continue
                n, c = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
                batch = msgspec.msgpack.decode(dctx.decompress(raw[16 : 16 + c], max_output_size=n))
                self.on_messages(batch["messages"])

    def send(self, message: dict, timeout: float = 30.0) -> None:
        import msgspec

        data = msgspec.msgpack.encode(message)
        asyncio.run_coroutine_threadsafe(self._ws.send(data), self._aloop).result(timeout)

    def set_value(self, handle, value) -> None:
        """What a browser sends when a control changes (any value, unchecked)."""
        message = {"type": "GuiUpdateMessage", "uuid": handle._impl.uuid, "updates": {}}
        message["updates"]["value"] = value
        self.send(message)

    def close(self) -> None:
        self._stop = True
        self._thread.join(5)


class RawClient(ViserClient):
    """A viser client (:class:`ViserClient`) that counts body frames, records the
    notifications it is shown, and sends any message (as a modified browser)."""

    def __init__(self, port: int):
        self.frames = 0
        self.notifications: list[tuple[str, str]] = []
        super().__init__(port)

    def on_messages(self, messages: list[dict]) -> None:
        if any(str(m.get("name", "")).startswith("/body/") for m in messages):
            self.frames += 1
        for m in messages:
            if m.get("type") == "NotificationShowMessage":
                self.notifications.append((m["props"]["title"], m["props"]["body"]))

    def notified(self, n: int, timeout: float = 30.0) -> list[tuple[str, str]]:
        """Wait for the ``n``-th notification; returns all so far."""
        wait_for(lambda: len(self.notifications) >= n, timeout, what=f"notification {n}")
        return list(self.notifications)


@contextmanager
def served_viewer():
    """``(app, loop, client)``: :func:`viewer_server` with a :class:`RawClient` connected and the
    body's nodes made."""
    with viewer_server() as (app, loop):
        client = RawClient(app.port)
        try:
            wait_for(lambda: app.node_names(), what="body nodes")
            yield app, loop, client
        finally:
            client.close()


@contextmanager
def native_client(endpoint, token: str, **options):
    """A native :class:`ClientApp` connected to ``endpoint`` (on a display the test provides:
    ``conftest``'s ``display`` fixture); ``options`` go to ``ClientApp``."""
    from softbody_server.client.app import ClientApp
    from softbody_server.client.sources import RemoteSource

    app = ClientApp(RemoteSource(f"127.0.0.1:{endpoint.port}", token=token), **options)
    try:
        yield app
    finally:
        app.close()


def draw_until(app, predicate, timeout: float = 60.0) -> bool:
    """Step and draw the native client until ``predicate(app)`` holds after a new frame; False
    when ``timeout`` seconds pass first."""
    end = time.perf_counter() + timeout
    while time.perf_counter() < end:
        if app.step() and predicate(app):
            return True
        app.present()
        time.sleep(0.01)
    return False


def wait_for(predicate, timeout=20.0, what="condition", interval=0.05):
    """Poll ``predicate`` every ``interval`` seconds until it holds; fail after ``timeout``."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(interval)
    raise AssertionError(f"timed out waiting for {what}")


def cpu_wait(pid: int | None = None, thread: int | None = None) -> float:
    """Seconds the thread ``thread`` (a native thread id; None: the main one) of process ``pid``
    (None: this one) has spent runnable but waiting for a CPU: the second field of Linux's
    ``schedstat``, readable while the process is a zombie too. This is the time a loaded machine
    withheld the CPU, which the program could not use; 0.0 where the kernel does not say, so a
    bound that leaves it out stays the strict one."""
    pid = os.getpid() if pid is None else pid
    path = f"/proc/{pid}/schedstat" if thread is None else f"/proc/{pid}/task/{thread}/schedstat"
    try:
        with open(path) as f:
            return int(f.read().split()[1]) * 1e-9
    except (OSError, IndexError, ValueError):
        return 0.0


def positions(loop) -> np.ndarray:
    """The simulation's particle positions, read on the simulation thread."""
    return loop.submit(lambda sim: np.array(sim.positions, np.float64)).result(60)


def rigid_residual(x: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``x`` minus the rigid motion of ``ref`` best fitting it (Kabsch), and the rotation."""
    cx, cr = x.mean(axis=0), ref.mean(axis=0)
    u, _, vt = np.linalg.svd((ref - cr).T @ (x - cx))
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    rot = vt.T @ d @ u.T
    return x - ((ref - cr) @ rot.T + cx), rot


class DefaultClick:
    """The viewer's default click on the bunny ``softbody serve`` starts with, measured against
    an unpushed twin started from the same state (the body's own remaining motion cancels out).

    The bunny (at ``resolution``; None: the default) is settled on the floor first. The click is
    the viewer's pick rule at the default pick radius along the default camera's centre ray
    (``server.viewer.nodes.frame_body``), held for ``CLICK_FORCE_SECONDS``, balanced as the
    viewer's click is (``commands.local_force``). Used by
    ``test_poke_strength`` and ``scripts/bench_poke.py``."""

    AFTER = 150  # frames run after the force is released

    def __init__(self, resolution: int | None = None):
        from softbody_server.runtime.builder import default_builder
        from softbody_server.server.viewer.panel import pick_radius
        from softbody_server.server.viewer.picking import (
            CLICK_FORCE_SECONDS,
            PATCH_STIFFNESS,
            pick_particles,
            push_strength,
        )

        sim = self.sim = default_builder("bunny", resolution=resolution)
        for _ in range(600):  # settle on the floor
            sim.step()
            if sim.max_speed() < 0.02:
                break
        self.rest = np.asarray(sim.positions, np.float64).copy()
        self.velocities = np.asarray(sim.velocities, np.float64).copy()
        lo, hi = self.rest.min(axis=0), self.rest.max(axis=0)
        size = self.size = float((hi - lo).max())
        a = self.cell_size = sim.model.cell_size
        p = sim.params
        self.strength = push_strength(particle_count=sim.model.particle_count,
                                      particle_mass=p.particle_mass, gravity=p.gravity,
                                      stiffness=p.stiffness, cell_size=a, size=size)  # fmt: skip
        centre = (lo + hi) / 2
        eye = centre + [0.0, 0.5 * size, 1.9 * size]
        d = (centre - [0.0, 0.1 * size, 0.0]) - eye
        self.direction = d / np.linalg.norm(d)
        self.picked, self.hit = pick_particles(self.rest, np.asarray(sim.alive), eye,
                                               self.direction, hit_radius=a,
                                               radius=pick_radius(a))  # fmt: skip
        self.click_frames = round(CLICK_FORCE_SECONDS / p.dt)
        self.k_patch = PATCH_STIFFNESS * p.stiffness * pick_radius(a) / a

    def run(self, force: float, frames: int | None = None, *, balanced: bool = True) -> np.ndarray:
        """The positions after each frame (``click_frames + AFTER`` of them) from the settled
        state, pushed with ``force`` [N per picked particle] for the click (0: the twin), or
        for ``frames`` frames (then ``max(frames, click_frames) + AFTER`` of them); balanced
        as the viewer's click is (``balanced=False``: the plain force, a click before issue
        14's dent). The watchdog is re-armed first; ``sim.paused`` afterwards says whether it
        tripped."""
        sim = self.sim
        sim.set_state(positions=self.rest, velocities=self.velocities)
        sim.paused = False
        if force:  # the viewer's slider sets force_strength too (the contact substeps)
            sim.set_params(force_strength=float(force))
            sim.set_local_force(self.picked, force * self.direction, balanced=balanced)
        on = self.click_frames if frames is None else int(frames)
        out = []
        for frame in range(max(on, self.click_frames) + self.AFTER):
            if frame == on:
                sim.clear_local_force()
            sim.step()
            out.append(np.asarray(sim.positions, np.float64).copy())
        return np.array(out)

    def moved(self, pushed: np.ndarray, twin: np.ndarray) -> np.ndarray:
        """Per frame: how far the picked patch is from the twin's, over the body's size."""
        return np.linalg.norm((pushed - twin)[:, self.picked].mean(axis=1), axis=1) / self.size

    def dent(self, pushed: np.ndarray, twin: np.ndarray) -> float:
        """The deformation alone (the rigid motion fitted out) of the picked patch along the
        push [m], the largest while the force is on."""
        dents = []
        for f in range(self.click_frames):
            res, rot = rigid_residual(pushed[f], twin[f])
            dents.append(float(res[self.picked].mean(axis=0) @ (rot @ self.direction)))
        return max(dents)

    def deformation(self, positions: np.ndarray) -> np.ndarray:
        """Per frame of ``positions (F, P, 3)``: the deformation of the picked patch, over the
        body's size: the mean displacement of the picked particles from the rigid motion of the
        settled body that best fits the whole body in that frame (Kabsch), so the body's
        sliding or tipping does not count."""
        out = []
        for x in positions:
            res, _ = rigid_residual(x, self.rest)
            out.append(float(np.linalg.norm(res[self.picked].mean(axis=0))))
        return np.array(out) / self.size

    def predicted_dent(self, force: float) -> float:
        """The static closed form ``F / k_patch`` for ``force`` per picked particle [m]."""
        return force * len(self.picked) / self.k_patch
