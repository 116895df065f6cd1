"""Does a browser page survive its skinned meshes being removed? (viser's client, found at stop 23)

Serves ``--scene`` (default ``pile``) to one page of Debian's headless chromium, then ``--switches``
times: a Reset (the bodies fall, so the skinned meshes are keyed again), and the page's render mode
switched between ``mesh`` and ``particles`` (the skinned meshes removed, then made again). It
prints every page error and whether the page's connection ended.

    python scripts/probe_skinned_remove.py                   # pile, 8 switches
    SOFTBODY_MESH_STREAM=plain python scripts/probe_skinned_remove.py

Seen with viser 1.1.1 (stop 23, load 10-15): in 3 of 3 runs with the skinned stream the page threw
``Cannot read properties of null (reading 'remove')`` 16 times (one per skinned mesh: its cleanup
reads its node's ref after the ref was set to null), its whole React tree unmounted and its
socket closed (code 1005, from the page), at the 1st-4th removal; with the plain stream, 0 in 4.
The server cannot change the client. It removes skinned meshes only when a browser's view really
changes (render mode, a cut or reload), not when another browser connects or leaves.

Exit status 1 when the page threw or left.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from conftest import CHROMIUM_ARGS  # noqa: E402 - the tests' chromium flags, one list


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="pile")
    ap.add_argument("--switches", type=int, default=8)
    args = ap.parse_args()

    from playwright.sync_api import sync_playwright

    from softbody_server.runtime import commands
    from softbody_server.runtime.builder import default_builder, warm_up
    from softbody_server.runtime.loop import SimulationLoop
    from softbody_server.server.viewer import ViewerApp

    sim = default_builder(args.scene)
    warm_up(sim)
    loop = SimulationLoop(sim, log_every=0)
    app = ViewerApp(loop, port=0, source=f"{args.scene}.toml", resolution=8, texture="marble")
    loop.start()
    events: list[str] = []
    t0 = time.perf_counter()

    def note(text: str) -> None:
        events.append(f"{time.perf_counter() - t0:7.2f} s  {text}")

    pw = sync_playwright().start()
    browser = pw.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
    try:
        page = browser.new_page(viewport={"width": 320, "height": 240})
        page.on("pageerror", lambda e: note(f"page error: {e}"))
        app.server.on_client_disconnect(lambda c: note(f"connection {c.client_id} ended"))
        page.goto(f"http://127.0.0.1:{app.port}/", timeout=60_000)
        end = time.monotonic() + 60
        while not app.server.get_clients() and time.monotonic() < end:
            time.sleep(0.1)
        page.wait_for_timeout(3000)
        for i in range(args.switches):
            mode = "particles" if i % 2 == 0 else "mesh"
            loop.send(commands.Reset())
            page.wait_for_timeout(700)
            note(f"render mode -> {mode}")
            for view in list(app.views.values()):
                app.set_render_mode(mode, view.client)
            page.wait_for_timeout(1500)
        connected = len(app.server.get_clients())
    finally:
        browser.close()
        pw.stop()
        app.stop()
        loop.stop()
    print("\n".join(events))
    errors = sum("page error" in e for e in events)
    print(f"page errors: {errors}; connected at the end: {connected}")
    return 0 if errors == 0 and connected == 1 else 1


if __name__ == "__main__":
    raise SystemExit(main())
