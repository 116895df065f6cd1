"""What the native client's Dear ImGui panel costs per frame (Mesa llvmpipe or the display's GL).

One client window (a synthetic ~30k-vertex textured mesh, re-uploaded every frame as with live
frames), the panel shown and hidden (F1) in alternating rounds; per frame: wall time of step +
swap + glFinish, and this process's CPU time (llvmpipe rasterises on its own threads). Prints
the medians and their ratio (shown / hidden). Without ``$DISPLAY`` a private Xvfb is started.

    python scripts/bench_panel.py [--size 1100x720] [--rounds 6] [--frames 30]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="1100x720")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--frames", type=int, default=30)
    args = ap.parse_args()
    if not os.environ.get("DISPLAY"):
        from softbody_server.client.xvfb import virtual_display

        with virtual_display(size="1280x1024x24"):
            run(args)
    else:
        run(args)


def run(args) -> None:
    from OpenGL import GL

    from softbody_server.client.app import ClientApp
    from softbody_server.client.sources import StaticSource
    from softbody_server.client.synthetic import block_body

    w, h = (int(v) for v in args.size.split("x"))
    topology, frame = block_body(12, mesh_vertices=30000)  # mesh buffers re-uploaded every draw
    app = ClientApp(StaticSource(topology, frame), mode="mesh", texture="marble", width=w,
                    height=h, panel=True)  # fmt: skip
    wall = {True: [], False: []}
    cpu = {True: [], False: []}
    try:
        for r in range(2 * args.rounds):
            shown = r % 2 == 0
            app.panel.visible = shown
            for _ in range(5):  # settle after the switch
                app.step()
                app.present()
            for _ in range(args.frames):
                t0, c0 = time.perf_counter(), time.process_time()
                app.step()
                app.present()
                GL.glFinish()
                wall[shown].append(1e3 * (time.perf_counter() - t0))
                cpu[shown].append(1e3 * (time.process_time() - c0))
    finally:
        app.close()
    med = {k: (statistics.median(wall[k]), statistics.median(cpu[k])) for k in (True, False)}
    print(f"window {w}x{h}, {len(wall[True])} frames each, medians:")
    print(f"  panel shown   {med[True][0]:7.2f} ms wall  {med[True][1]:7.2f} ms CPU")
    print(f"  panel hidden  {med[False][0]:7.2f} ms wall  {med[False][1]:7.2f} ms CPU")
    print(f"  ratio shown/hidden: wall {med[True][0] / med[False][0]:.2f}, "
          f"CPU {med[True][1] / med[False][1]:.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
