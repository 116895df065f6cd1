"""Benchmark the native client on Mesa llvmpipe (or whatever GL the display has).

Measures, each as the median of many repetitions in one run:

1. frame time of a ~30k-vertex textured, lit mesh (Gouraud and per-pixel Phong): the vertex and
   normal buffers are re-uploaded every frame, as with live frames;
2. frame time of the springs mode of a 20³ lattice (8000 particles, 26 neighbours);
3. selection-buffer pick time over 8000 particles (GL_SELECT, one name per particle);
4. end-to-end latency from an F key press (the client's own key handler: pick + send) to the
   first drawn frame that shows the push, against a real server in its own process (Simulator
   + SimulationLoop at 100 Hz streaming at 50 Hz + native endpoint, loopback WebSocket); the
   body is rebuilt at rest (a Reload message) before each press.

Frame time = draw + glFinish + swap (no vsync). Without ``$DISPLAY`` a private Xvfb is started.

    python scripts/bench_client.py [--size 1024x768] [--repeats 60] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import numpy as np


def _median_ms(samples: list[float]) -> float:
    return 1e3 * statistics.median(samples)


CPU_MS: dict[str, float] = {}


def _frame_times(app, frames: int, *, change=None, label: str = "") -> list[float]:
    """Wall time of full frames (step + swap); ``change(app)`` runs before each (new data).
    The median CPU time of this process per frame (all threads: llvmpipe rasterises on its
    own threads) goes to ``CPU_MS[label]``: less sensitive to other processes on the machine."""
    from OpenGL import GL

    out, cpu = [], []
    for _ in range(5):  # warm-up: first uploads, shader compile
        app.step()
        app.present()
    for _ in range(frames):
        if change is not None:
            change(app)
        t0, c0 = time.perf_counter(), time.process_time()
        app.step()
        app.present()
        GL.glFinish()
        out.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    if label:
        CPU_MS[label] = _median_ms(cpu)
    return out


def bench_render(size, repeats: int) -> dict:
    from softbody_server.client.app import ClientApp
    from softbody_server.client.sources import StaticSource
    from softbody_server.client.synthetic import block_body

    results = {}
    topology, frame = block_body(20, mesh_vertices=30_000)
    app = ClientApp(StaticSource(topology, frame), mode="mesh", texture="marble",
                    width=size[0], height=size[1])  # fmt: skip
    from OpenGL import GL

    results["gl_renderer"] = GL.glGetString(GL.GL_RENDERER).decode()
    results["gl_version"] = GL.glGetString(GL.GL_VERSION).decode()
    rng = np.random.default_rng(0)
    base = frame.mesh_vertices.copy()

    def wobble(a):  # new vertex data every frame, as a live body sends
        a.source.frame.mesh_vertices[:] = base + rng.normal(0, 1e-4, base.shape).astype(np.float32)

    results["mesh_vertices"] = int(len(topology.mesh_rest))
    results["mesh_faces"] = int(len(topology.faces))
    samples = _frame_times(app, repeats, change=wobble, label="mesh_gouraud")
    results["mesh_gouraud_frame_ms"] = _median_ms(samples)
    results["mesh_gouraud_draw_ms"] = statistics.median(app.draw_ms[-repeats:])
    app.renderer.per_pixel = True
    samples = _frame_times(app, repeats, change=wobble, label="mesh_phong")
    results["mesh_phong_frame_ms"] = _median_ms(samples)
    app.renderer.per_pixel = False

    app.set_mode("springs")
    results["springs"] = int(len(topology.springs))
    results["springs_frame_ms"] = _median_ms(_frame_times(app, repeats, label="springs"))
    results["springs_draw_ms"] = statistics.median(app.draw_ms[-repeats:])
    app.set_mode("particles")
    results["particles_frame_ms"] = _median_ms(_frame_times(app, repeats, label="particles"))
    app.set_mode("cubes")
    results["cubes_frame_ms"] = _median_ms(_frame_times(app, repeats, label="cubes"))

    # picking over 8000 particles at the centre of the window (16 px rectangle)
    app.set_mode("particles")
    app.step()
    w, h = app.size
    app.cursor = (w / 2, h / 2)
    picks, hits = [], 0
    for _ in range(max(10, repeats // 2)):
        t0 = time.perf_counter()
        hits = len(app.pick())
        picks.append(time.perf_counter() - t0)
    results["pick_particles"] = int(len(topology.rest_positions))
    results["pick_ms"] = _median_ms(picks)
    results["pick_hits"] = hits
    positions = app.source.frame.positions
    full = []
    for _ in range(max(10, repeats // 2)):
        t0 = time.perf_counter()
        n = len(app.renderer.pick(w / 2, h / 2, positions, app.camera, w, h, cull=False))
        full.append(time.perf_counter() - t0)
    assert n == hits, (n, hits)
    results["pick_all_named_ms"] = _median_ms(full)
    app.close()
    results.update({f"{k}_cpu_ms": v for k, v in CPU_MS.items()})
    return results


def _zero_gravity_builder(source, **options):
    from softbody_server.physics.simulator import Simulator

    sim = Simulator.from_mesh(source, **options)
    sim.set_params(gravity=(0.0, 0.0, 0.0))  # at rest until pushed
    return sim


def _serve_child(ports, resolution: int) -> None:
    """The server in its own process, as ``softbody serve`` runs it (loop + native endpoint)."""
    from softbody_server.runtime.loop import SimulationLoop
    from softbody_server.server.native import NativeEndpoint

    def builder(source, **options):
        options.setdefault("resolution", resolution)
        return _zero_gravity_builder(source, **options)

    sim = builder("cube")
    # compile what the loop will call, as `softbody serve` does, plus the forced path; rewind
    sim.set_local_force([0], np.array([0.0, 0.0, 1e-6]))
    sim.step()
    sim.clear_local_force()
    sim.step()
    sim.mesh_vertices()
    sim.particle_stress()
    sim.reset()
    loop = SimulationLoop(sim, log_every=0).start()
    endpoint = NativeEndpoint(loop, port=0, builder=builder, source="cube").start()
    ports.put(endpoint.port)
    while True:
        time.sleep(1.0)


def bench_latency(size, presses: int, resolution: int) -> dict:
    import multiprocessing

    import glfw

    from softbody_server.client.app import ClientApp
    from softbody_server.client.sources import RemoteSource

    ctx = multiprocessing.get_context("spawn")
    ports = ctx.Queue()
    server = ctx.Process(target=_serve_child, args=(ports, resolution), daemon=True)
    server.start()
    try:
        port = ports.get(timeout=120)
        source = RemoteSource(f"127.0.0.1:{port}", rate=100.0)
        app = ClientApp(source, mode="particles", texture="none", width=size[0], height=size[1])
        first, pixel = [], []
        try:
            for _ in range(presses):
                _settle_after_reload(app)
                t_first, t_pixel = _press_and_watch(app, glfw)
                if t_first is not None:
                    first.append(t_first)
                if t_pixel is not None:
                    pixel.append(t_pixel)
            particles = int(len(app.source.topology.alive))
        finally:
            app.close()
    finally:
        server.terminate()
        server.join(5)
    return {
        "latency_particles": particles,
        "latency_presses": presses,
        "latency_first_frame_ms": _median_ms(first) if first else float("nan"),
        "latency_first_frame_max_ms": 1e3 * max(first) if first else float("nan"),
        "latency_one_pixel_ms": _median_ms(pixel) if pixel else float("nan"),
        "latency_measured": len(first),
    }


def _settle_after_reload(app) -> None:
    """Rebuild the body at rest (a Reload message) and draw until the client shows it."""
    version = app.source.topology.version if app.source.topology is not None else None
    if version is not None:
        app.source.reload()
    end = time.perf_counter() + 60
    while time.perf_counter() < end:
        app.step()
        app.present()
        t, f = app.source.topology, app.source.frame
        if t is not None and f is not None and t.version != version:
            if f.topology_version == t.version:
                break
    for _ in range(5):
        app.step()
        app.present()


def _press_and_watch(app, glfw) -> tuple[float | None, float | None]:
    """Press F over the particle nearest the window centre; seconds until the first drawn
    frame showing any push along the view direction, and one showing a ≥ 1 pixel push."""
    frame = app.source.frame
    xy = app.camera.project(frame.positions, *app.size)
    alive = np.flatnonzero(app.source.topology.alive)
    i = alive[np.argmin(np.linalg.norm(xy[alive] - np.array(app.size) / 2, axis=1))]
    app.on_cursor(app.window, *xy[i])
    start_pos = frame.positions.copy()
    start_seq = frame.seq
    view = app.camera.view_direction
    metres_per_pixel = (
        2 * app.camera.distance * np.tan(np.radians(app.camera.fovy) / 2) / app.size[1]
    )
    t0 = time.perf_counter()
    app.on_key(app.window, glfw.KEY_F, 0, glfw.PRESS, 0)  # pick + send, as for a user
    picked = app.picked.copy()
    t_first = t_pixel = None
    while time.perf_counter() - t0 < 2.0 and t_pixel is None and len(picked):
        app.step()  # poll + draw
        app.present()
        f = app.source.frame
        if f is None or f.seq == start_seq or len(f.positions) != len(start_pos):
            continue
        d = float(np.mean((f.positions[picked] - start_pos[picked]) @ view))
        now = time.perf_counter()
        if t_first is None and d > 1e-6:
            t_first = now - t0
        if d > metres_per_pixel:
            t_pixel = now - t0
    app.on_key(app.window, glfw.KEY_F, 0, glfw.RELEASE, 0)
    if not len(picked):
        print(f"  press: nothing picked at {xy[i]} (particle {i})", file=sys.stderr)
    elif t_first is None:
        print(f"  press: {len(picked)} picked, no push seen within 2 s", file=sys.stderr)
    return t_first, t_pixel


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="1024x768")
    parser.add_argument("--repeats", type=int, default=60)
    parser.add_argument("--presses", type=int, default=10)
    parser.add_argument("--resolution", type=int, default=10, help="latency body resolution")
    parser.add_argument("--json", default=None, help="write the figures to this file")
    args = parser.parse_args(argv)
    size = tuple(int(v) for v in args.size.split("x"))

    import softbody_server.client  # noqa: F401 - GL platform defaults

    def run() -> dict:
        out = {"size": args.size, "python": platform.python_version(), "cpus": os.cpu_count()}
        out.update(bench_render(size, args.repeats))
        out.update(bench_latency(size, args.presses, args.resolution))
        return out

    if os.environ.get("DISPLAY"):
        results = run()
    else:
        from softbody_server.client.xvfb import virtual_display

        with virtual_display():
            results = run()
    width = max(len(k) for k in results)
    for key, value in results.items():
        text = f"{value:.2f}" if isinstance(value, float) else str(value)
        print(f"{key:<{width}}  {text}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
