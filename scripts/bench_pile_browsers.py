"""The ``pile`` scene served to real browsers (issue 10): does physics keep 100 Hz?

Starts the viewer in this process on the bundled ``pile`` scene (4 bodies with body-body
contacts), opens ``--browsers`` pages of Debian's headless chromium (software WebGL) on it, and
re-drops the pile every ``--reset`` seconds so the bodies keep colliding and the frames keep
streaming. After ``--warmup`` seconds with every page connected it counts, over ``--seconds``:
the loop's steps per wall second, its missed deadlines (a step that ended after its 10 ms slot),
the frames the viewer applied per second, and the load of the machine.

    python scripts/bench_pile_browsers.py                    # 4 browsers, 20 s
    python scripts/bench_pile_browsers.py --browsers 0       # nobody watching
    python scripts/bench_pile_browsers.py --json out.json
    python scripts/bench_pile_browsers.py --scene bunny --resolution 22 --browsers 1

A mesh (``--scene bunny``, a bundled name or a path) is served at ``--resolution`` like
``softbody serve MESH --resolution N``; a Reset every ``--reset`` seconds drops it again. It also
prints the grid slider's maximum the viewer fitted from the measured cost
(``grid_slider_max``, issue 15: rerun with ``--resolution`` at it).

Exit status 0 when physics holds 100 Hz (within 2 Hz) with < 1 % missed deadlines, 1 when not.
Chromium runs on the same machine: on a 2-core machine its rendering competes with the server,
so it also reports the slot budget (:mod:`softbody_server.runtime.budget`): the misses the
simulation thread's CPU wait explains, the others (``missed_unexplained``: the server's own),
each phase's run / CPU wait / blocked time per slot and each server thread's CPU per frame.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from conftest import CHROMIUM_ARGS  # noqa: E402 - the tests' chromium flags, one list


class Rebuilds:
    """Counts the viewer's scene rebuilds (every node made again: a new topology, a browser
    connecting or leaving) and the browsers' connects, by wrapping ``BodyNodes.rebuild``."""

    def __init__(self, app) -> None:
        from softbody_server.server.viewer import nodes

        self.count = self.connects = self.disconnects = 0
        self.events: list[str] = []  # why a connection ended: its close codes, the server's log
        self._cls, self._orig = nodes.BodyNodes, nodes.BodyNodes.rebuild
        self._live = app.server._websock_server._live_connections  # viser's, by client id
        self._connections: dict = {}

        def rebuild(this, *a, **k):
            self.count += 1
            return self._orig(this, *a, **k)

        def connected(client) -> None:
            self.connects += 1
            self._connections[client.client_id] = self._live.get(client.client_id)

        def disconnected(client) -> None:
            self.disconnects += 1
            ws = self._connections.pop(client.client_id, None)
            rcvd = getattr(getattr(ws, "protocol", None), "close_rcvd", None)
            sent = getattr(getattr(ws, "protocol", None), "close_sent", None)
            self.events.append(
                f"client {client.client_id} left at {time.perf_counter():.2f}: close code "
                f"{getattr(ws, 'close_code', None)} reason {getattr(ws, 'close_reason', None)!r}, "
                f"received {rcvd}, sent {sent}"
            )

        nodes.BodyNodes.rebuild = rebuild
        app.server.on_client_connect(connected)
        app.server.on_client_disconnect(disconnected)
        self._log = _Collect(self.events)
        for name in ("websockets", "viser", "softbody_server"):
            logging.getLogger(name).addHandler(self._log)

    def close(self) -> None:
        self._cls.rebuild = self._orig
        for name in ("websockets", "viser", "softbody_server"):
            logging.getLogger(name).removeHandler(self._log)


class _Collect(logging.Handler):
    """Keeps the warnings and errors the server logs (a connection handler that failed)."""

    def __init__(self, into: list[str]) -> None:
        super().__init__(logging.WARNING)
        self.into = into

    def emit(self, record: logging.LogRecord) -> None:
        text = record.getMessage()
        if record.exc_info and record.exc_info[1] is not None:
            text += f": {record.exc_info[0].__name__}: {record.exc_info[1]}"
        at = time.perf_counter()
        self.into.append(f"log {record.name} {record.levelname} at {at:.2f}: {text}")


def watch_page(page, index: int, into: list[str]) -> None:
    """Keeps what a page says went wrong: a crash or an uncaught error, with the top of its JS
    stack (delivered when playwright is next called: at the latest, closing the browser; the
    figures list them after that). Not its console: playwright fetching every
    console line of four busy pages put tens of seconds of backlog behind the next call."""
    page.on("crash", lambda _p: into.append(f"page {index} crashed at {time.perf_counter():.2f}"))

    def error(exc) -> None:
        where = (getattr(exc, "stack", "") or "").splitlines()[1:3]  # the top of its JS stack
        into.append(f"page {index} error at {time.perf_counter():.2f}: {exc} {' '.join(where)}")

    page.on("pageerror", error)


def measure(
    seconds: float = 20.0,
    *,
    browsers: int = 4,
    scene: str = "pile",
    warmup: float = 5.0,
    reset: float = 3.0,
    width: int = 800,
    height: int = 600,
    quiet: bool = False,
    nice: int | None = None,
    resolution: int | None = None,
) -> dict:
    """Run the server with ``browsers`` chromium pages; returns the figures (a dict)."""
    from softbody_server.runtime import commands
    from softbody_server.runtime.budget import SERVER_ROLES, window_figures, window_start
    from softbody_server.runtime.builder import default_builder, resolve_source, warm_up
    from softbody_server.runtime.loop import SimulationLoop
    from softbody_server.server.viewer import ViewerApp

    is_scene = resolve_source(scene)[0] == "scene"
    sim = default_builder(scene, resolution=resolution)
    warm_up(sim)
    loop = SimulationLoop(sim, log_every=0, **({"nice": nice} if nice is not None else {}))
    source = f"{scene}.toml" if is_scene and not scene.endswith(".toml") else scene
    app = ViewerApp(loop, port=0, source=source, resolution=resolution or 8, texture="marble")
    loop.start()
    rebuilds = Rebuilds(app)
    pw = browser = None
    try:
        pages = []
        if browsers:
            from playwright.sync_api import sync_playwright

            pw = sync_playwright().start()
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            for index in range(browsers):
                page = browser.new_page(viewport={"width": width, "height": height})
                watch_page(page, index, rebuilds.events)
                page.goto(f"http://127.0.0.1:{app.port}/", timeout=60_000)
                pages.append(page)
            end = time.perf_counter() + 60.0
            while len(app.server.get_clients()) < browsers:
                if time.perf_counter() > end:
                    raise RuntimeError("the browsers did not connect within 60 s")
                time.sleep(0.1)
        loop.send(commands.Reset()).result(10)
        t_start = time.perf_counter()
        last_reset = t_start
        samples: dict = {}
        frames_at = {}
        while True:
            now = time.perf_counter()
            if now - last_reset >= reset:
                loop.send(commands.Reset())  # drop the pile again: contacts, frames
                last_reset = now
            if "t0" not in samples and now - t_start >= warmup:
                samples.update(t0=now, steps0=loop._steps, missed0=loop._missed,
                               published0=loop._published, load0=os.getloadavg()[0])  # fmt: skip
                frames_at[0] = app.stream.frames
                counts0 = (rebuilds.count, rebuilds.connects, rebuilds.disconnects)
                budget0 = window_start(loop.budget)
            if "t0" in samples and now - samples["t0"] >= seconds:
                samples.update(t1=now, steps1=loop._steps, missed1=loop._missed,
                               published1=loop._published)  # fmt: skip
                frames_at[1] = app.stream.frames
                counts1 = (rebuilds.count, rebuilds.connects, rebuilds.disconnects)
                viser = app.server._websock_server._server_thread.name  # viser's event loop
                roles = {**SERVER_ROLES, viser: "viser_loop"}
                frames = samples["published1"] - samples["published0"]
                budget = window_figures(loop.budget, budget0, frames, roles)
                break
            time.sleep(0.05)
        clients = len(app.server.get_clients())
        stats = loop.stats
        grid_max = int(app.gui_grid.max)  # fitted from the measured cost (issue 15)
        events = list(loop.stats.events)
    finally:
        if browser is not None:
            browser.close()
        if pw is not None:
            pw.stop()
        rebuilds.close()
        app.stop()
        loop.stop()
    wall = samples["t1"] - samples["t0"]
    steps = samples["steps1"] - samples["steps0"]
    missed = samples["missed1"] - samples["missed0"]
    fig = {
        "scene": scene,
        "browsers": browsers,
        "viewport": f"{width}x{height}",
        "clients_connected": clients,
        "seconds": round(wall, 2),
        "resolution": resolution,
        "grid_slider_max": grid_max,
        "particles": int(sim.model.particle_count),
        "springs": int(sim.model.spring_count),
        "bodies": len(sim.model.parts),
        "physics_hz": steps / wall,
        "steps": steps,
        "missed_deadlines": missed,
        "missed_fraction": missed / max(steps, 1),
        "step_ms_median": stats.step_ms,
        "frames_published_per_s": (samples["published1"] - samples["published0"]) / wall,
        "viewer_frames_applied_per_s": (frames_at[1] - frames_at[0]) / wall,
        # in the window: scenes rebuilt (every node made again), browsers (re)connecting, leaving
        "viewer_rebuilds": counts1[0] - counts0[0],
        "browser_connects": counts1[1] - counts0[1],
        "browser_disconnects": counts1[2] - counts0[2],
        "watchdog_events": len(events),
        "connection_events": list(rebuilds.events),  # why a connection ended, if one did
        # the window on the clock of the events above
        "window_perf_counter": [round(samples["t0"], 2), round(samples["t1"], 2)],
        "cpu_count": os.cpu_count(),
        "load_average_1min": samples["load0"],
        "physics_nice": nice,
        "physics_nice_refused": getattr(loop, "nice_refused", None),
        **budget,
    }
    fig["targets_met"] = bool(
        abs(fig["physics_hz"] - 100.0) < 2.0 and fig["missed_fraction"] < 0.01
    )
    if not quiet:
        for k, v in fig.items():
            print(f"{k:30s} {round(v, 4) if isinstance(v, float) else v}")
    return fig


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--browsers", type=int, default=4)
    ap.add_argument("--scene", default="pile", help="a bundled scene, or a mesh")
    ap.add_argument("--resolution", type=int, default=None, help="a mesh's grid [cells]")
    ap.add_argument("--reset", type=float, default=3.0, help="seconds between Resets")
    ap.add_argument("--warmup", type=float, default=5.0)
    ap.add_argument("--size", default="800x600", help="each page's viewport, WxH")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--nice", type=int, default=None, help="the physics thread's nice value")
    args = ap.parse_args()
    if args.browsers and not Path(CHROMIUM).exists():
        print(f"{CHROMIUM} is not installed", file=sys.stderr)
        return 2
    width, height = (int(v) for v in args.size.split("x"))
    fig = measure(args.seconds, browsers=args.browsers, scene=args.scene, warmup=args.warmup,
                  width=width, height=height, nice=args.nice,
                  resolution=args.resolution, reset=args.reset)  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(fig, indent=2))
    return 0 if fig["targets_met"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
