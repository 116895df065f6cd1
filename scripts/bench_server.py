"""Server benchmark: N browsers' worth of viser protocol clients watching a 30k-vertex body.

Checks the issue's targets: physics holds 100 Hz with < 1 % missed deadlines while every client
receives >= 30 frames/s; reports the server's CPU time per frame and the bytes per frame, and
the grid slider's maximum the viewer fitted from the measured step time (``grid_slider_max``:
rerun with ``--resolution`` at it to check that the slider's largest grid holds real time).

The clients are raw websocket clients speaking viser's wire protocol (the same bytes a browser
gets: zstd-compressed msgpack + raw array buffers); they run in a separate process so their CPU
time is not counted as the server's. A frame = one websocket window that updates the body.

    python scripts/bench_server.py                       # 4 clients, 20 s, torus of 30k vertices
    python scripts/bench_server.py --clients 0           # the same with nobody watching
    python scripts/bench_server.py --seconds 30 --resolution 16 --compare-mesh-nodes --json out.json

"server_cpu_ms_per_frame" is the whole server process's CPU time (physics, frame snapshots,
the viewer's streamer thread, viser's serialisation and sending to every client) divided by the
frames published. Exit status 0 when the targets are met, 1 when not.

Under a shared machine's load the raw missed deadlines say little, so it also reports the
simulation thread's slot budget (:mod:`softbody_server.runtime.budget`): the misses its CPU wait
explains and the others (``missed_unexplained``: the server's own), each phase's wall / run /
CPU wait / blocked (GIL) time per slot, and every server thread's CPU per frame (physics,
streamer = frame encode, viser_loop = viser's serialisation and sending to every client).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# --------------------------------------------------------------------------- client process
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from live import CAMERA  # noqa: E402 - the camera message the tests' clients send

CAMERA_MESSAGE = {**CAMERA, "image_height": 720, "image_width": 1280}


async def _client(url: str, seconds: float, prefix: str, out: dict) -> None:
    import msgspec
    import viser
    import websockets
    import zstandard

    dctx = zstandard.ZstdDecompressor()
    frames = 0
    body_bytes = 0
    wire_bytes = 0
    first = None
    async with websockets.connect(
        url,
        subprotocols=[f"viser-v{viser.__version__}"],
        max_size=None,
        compression=None,
        open_timeout=30,
    ) as ws:
        # viser counts a connection as a client once it reports its camera, as browsers do.
        await ws.send(msgspec.msgpack.encode(CAMERA_MESSAGE))
        deadline = time.perf_counter() + seconds + 3.0
        while time.perf_counter() < deadline:
            try:
                raw = await asyncio.wait_for(ws.recv(), timeout=1.0)
            except TimeoutError:
                continue
            n_inner = int.from_bytes(raw[0:8], "little")
            n_comp = int.from_bytes(raw[8:16], "little")
            inner = dctx.decompress(raw[16 : 16 + n_comp], max_output_size=n_inner)
            batch = msgspec.msgpack.decode(inner)
            # the body's updates: vertices (plain), bones and node poses (skinned: every frame
            # sends each part's pose), not the GUI's
            is_frame = any(
                m.get("type") != "GuiUpdateMessage" and str(m.get("name", "")).startswith(prefix)
                for m in batch["messages"]
            )
            now = time.perf_counter()
            if not is_frame:
                continue
            if first is None:
                first = now + 3.0  # skip the first 3 s (scene backlog, warm-up)
                # a loaded server's first frame may come late: count a full window after it
                deadline = max(deadline, min(first + seconds + 0.5, deadline + 30.0))
                continue
            if now < first:
                continue
            if now > first + seconds:
                break
            frames += 1
            wire_bytes += len(raw)
            body_bytes += sum(batch["binaryBufferLengths"])
    span = seconds
    out.update(
        fps=frames / span,
        frames=frames,
        wire_bytes_per_frame=wire_bytes / max(frames, 1),
        array_bytes_per_frame=body_bytes / max(frames, 1),
    )


def run_clients(url: str, count: int, seconds: float, prefix: str) -> list[dict]:
    results = [dict() for _ in range(count)]
    if count == 0:  # baseline: the same run with nobody watching
        time.sleep(seconds + 3.5)
        return results

    async def main():
        await asyncio.gather(*(_client(url, seconds, prefix, r) for r in results))

    asyncio.run(main())
    return results


# --------------------------------------------------------------------------- server process
def make_torus(path: Path, vertices: int) -> Path:
    import trimesh

    minor = 150
    major = max(8, vertices // minor)
    mesh = trimesh.creation.torus(
        major_radius=1.0, minor_radius=0.45, major_sections=major, minor_sections=minor
    )
    mesh.export(path)
    return path


def compare_mesh_nodes(sim, *, frames: int = 20) -> dict:
    """Per-frame cost of three ways to show a textured deforming mesh in viser 1.1 (no client):
    the palette split used by the app, one plain mesh (one colour: the lower bound), and a
    vertex-coloured GLB re-sent every frame (``add_mesh_trimesh`` cannot update in place)."""
    import trimesh
    import viser

    from softbody_server.server.viewer.palette import make_palette, split_by_palette
    from softbody_server.textures import load_texture, sample_trilinear

    server = viser.ViserServer(port=0, verbose=False)
    faces = np.asarray(sim.visible_faces())
    colours = sample_trilinear(load_texture("marble"), sim.rest_vertices)
    vertices = np.asarray(sim.mesh_vertices()[0])
    out = {}
    t0 = time.perf_counter()
    parts = split_by_palette(colours, faces, make_palette(colours, faces))
    out["palette_build_ms"] = 1e3 * (time.perf_counter() - t0)
    handles = [
        server.scene.add_mesh_simple(f"/p/{i}", vertices[ids], f, color=tuple(map(int, c)))
        for i, (ids, f, c) in enumerate(
            zip(parts.vertex_ids, parts.faces, parts.palette, strict=True)
        )
    ]
    single = server.scene.add_mesh_simple("/single", vertices, faces)

    def timed(fn) -> float:
        c0 = time.thread_time()
        for k in range(frames):
            fn(vertices + np.float32(1e-4 * (k + 1)))
        return 1e3 * (time.thread_time() - c0) / frames

    def palette(v):
        with server.atomic():
            for h, ids in zip(handles, parts.vertex_ids, strict=True):
                h.vertices = v[ids]

    def plain(v):
        single.vertices = v

    glb_bytes = []

    def glb(v):
        mesh = trimesh.Trimesh(v, faces, vertex_colors=colours, process=False)
        glb_bytes.append(len(trimesh.exchange.gltf.export_glb(trimesh.Scene(mesh))))
        server.scene.add_mesh_trimesh("/glb", mesh)

    out["palette_cpu_ms"] = timed(palette)
    out["palette_bytes"] = 12 * parts.sent_vertices
    out["palette_parts"] = len(parts.vertex_ids)
    out["plain_cpu_ms"] = timed(plain)
    out["plain_bytes"] = 12 * len(vertices)
    out["glb_cpu_ms"] = timed(glb)
    out["glb_bytes"] = int(np.mean(glb_bytes))
    server.stop()
    return out


class StackSampler:
    """Samples where the server's threads are every ``interval`` s (``sys._current_frames``):
    the innermost frames of this repository or viser, counted per thread role."""

    def __init__(self, roles: dict[str, str], interval: float = 0.005):
        import threading

        self.roles, self.interval = roles, interval
        self.counts: dict[str, dict[str, int]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sampler", daemon=True)

    def start(self):
        self._thread.start()
        return self

    def _run(self) -> None:
        import threading

        me = threading.get_ident()
        while not self._stop.wait(self.interval):
            names = {t.ident: t.name for t in threading.enumerate()}
            for ident, frame in sys._current_frames().items():
                name = names.get(ident, "?")
                role = next((r for p, r in self.roles.items() if name.startswith(p)), None)
                if ident == me or role is None:
                    continue
                top, ours = frame.f_code, None
                f = frame
                while f is not None and ours is None:  # the innermost frame of ours or viser's
                    if "softbody_server" in f.f_code.co_filename or "viser" in f.f_code.co_filename:
                        ours = f.f_code
                    f = f.f_back
                where = f"{Path(top.co_filename).name}:{top.co_name}"
                if ours is not None and ours is not top:
                    where = f"{Path(ours.co_filename).name}:{ours.co_name} > {where}"
                per = self.counts.setdefault(role, {})
                per[where] = per.get(where, 0) + 1

    def stop(self) -> dict:
        self._stop.set()
        self._thread.join()
        out = {}
        for role, per in self.counts.items():
            total = sum(per.values())
            out[role] = [(k, round(v / total, 3)) for k, v in sorted(per.items(),
                         key=lambda kv: -kv[1])[:8]]  # fmt: skip
        return out


def _mean(values) -> float:
    values = list(values)
    return float(np.mean(values)) if values else 0.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--vertices", type=int, default=30000)
    ap.add_argument("--mesh", default=None, help="use this mesh instead of the generated torus")
    ap.add_argument("--scene", default=None, help="a bundled scene (or .toml) instead of a mesh")
    ap.add_argument("--profile", action="store_true", help="sample the server threads' stacks")
    ap.add_argument("--nice", type=int, default=None, help="the physics thread's nice value")
    ap.add_argument("--resolution", type=int, default=16, help="cells along the longest side")
    ap.add_argument("--render-mode", default="mesh")
    ap.add_argument("--stream-hz", type=float, default=50.0)
    ap.add_argument("--gil-switch", type=float, default=0.0005, help="loop's GIL switch [s]")
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument(
        "--compare-mesh-nodes", action="store_true", help="also time palette vs plain vs GLB"
    )
    ap.add_argument(
        "--client-only", nargs=3, metavar=("URL", "N", "SECONDS"), help=argparse.SUPPRESS
    )
    args = ap.parse_args()

    if args.client_only:
        url, n, seconds = args.client_only
        print(json.dumps(run_clients(url, int(n), float(seconds), "/body/")))
        return 0

    from softbody_server.physics.simulator import Simulator
    from softbody_server.runtime import commands
    from softbody_server.runtime.budget import SERVER_ROLES, window_figures, window_start
    from softbody_server.runtime.builder import warm_up
    from softbody_server.runtime.loop import SimulationLoop
    from softbody_server.server.viewer import ViewerApp

    tmp = Path(tempfile.mkdtemp(prefix="softbody-bench-"))
    t0 = time.perf_counter()
    if args.scene:
        from softbody_server.runtime.builder import default_builder

        mesh = Path(args.scene)
        sim = default_builder(args.scene)
    else:
        mesh = Path(args.mesh) if args.mesh else make_torus(tmp / "torus.ply", args.vertices)
        sim = Simulator.from_mesh(str(mesh), resolution=args.resolution)
    warm_up(sim)  # compile every kernel variant first, then start from rest
    build_s = time.perf_counter() - t0
    comparison = compare_mesh_nodes(sim) if args.compare_mesh_nodes else {}
    loop = SimulationLoop(sim, stream_hz=args.stream_hz, log_every=0, gil_switch_s=args.gil_switch,
                          **({"nice": args.nice} if args.nice is not None else {}))  # fmt: skip
    app = ViewerApp(
        loop, port=0, source=str(mesh), render_mode=args.render_mode, resolution=args.resolution
    )
    loop.start()
    url = f"ws://127.0.0.1:{app.port}"
    topo = None
    while topo is None:
        time.sleep(0.05)
        topo = loop.topology

    proc = subprocess.Popen(
        [sys.executable, __file__, "--client-only", url, str(args.clients), str(args.seconds)],
        stdout=subprocess.PIPE,
        text=True,
    )
    # Keep the body moving (a resting body streams nothing): swing a global force around.
    strength = 0.3 * float(sim.params.force_strength)
    start = time.perf_counter()
    sampled = False
    samples = {}
    while proc.poll() is None:
        t = time.perf_counter() - start
        angle = 2.0 * np.pi * t / 1.5
        loop.send(commands.SetGlobalForce(strength * np.array([np.cos(angle), 0.6, np.sin(angle)])))
        if not sampled and t > 3.0:  # clients start counting ~3 s after their first frame
            sampled = True
            samples["t0"] = time.perf_counter()
            samples["cpu0"] = time.process_time()
            samples["steps0"] = loop._steps
            samples["missed0"] = loop._missed
            samples["frames0"] = app.stream.frames
            samples["published0"] = loop._published
            samples["budget0"] = window_start(loop.budget)
            roles = {**SERVER_ROLES, app.server._websock_server._server_thread.name: "viser_loop"}
            sampler = StackSampler(roles).start() if args.profile else None
        time.sleep(0.1)
        if sampled and "t1" not in samples and t > 3.0 + args.seconds:
            samples["t1"] = time.perf_counter()
            samples["cpu1"] = time.process_time()
            samples["steps1"] = loop._steps
            samples["missed1"] = loop._missed
            samples["frames1"] = app.stream.frames
            samples["published1"] = loop._published
            samples["budget"] = window_figures(
                loop.budget,
                samples["budget0"],
                samples["published1"] - samples["published0"],
                roles,
            )
            if sampler is not None:
                samples["profile"] = sampler.stop()
            step_ms = loop.stats.step_ms
            stream_cpu_ms = app.stream.cpu_ms
            grid_max = int(app.gui_grid.max)  # fitted from the measured step (issue 15)
    clients = json.loads(proc.stdout.read())
    app.stop()
    loop.stop()
    if "t1" not in samples:
        raise SystemExit("clients finished before the measurement window closed")

    wall = samples["t1"] - samples["t0"]
    steps = samples["steps1"] - samples["steps0"]
    missed = samples["missed1"] - samples["missed0"]
    published = samples["published1"] - samples["published0"]
    cpu = samples["cpu1"] - samples["cpu0"]
    result = {
        "mesh": mesh.name,
        "vertices": topo.vertex_count,
        "faces": len(topo.faces),
        "particles": topo.particle_count,
        "springs": topo.spring_count,
        "render_mode": args.render_mode,
        "clients": args.clients,
        "seconds": wall,
        "build_s": build_s,
        "physics_hz": steps / wall,
        "missed_fraction": missed / max(steps, 1),
        "step_ms_median": step_ms,
        "grid_slider_max": grid_max,
        "frames_published_per_s": published / wall,
        "server_cpu_ms_per_frame": 1e3 * cpu / published if published else None,
        "frame_compute_ms": loop.stats.frame_ms,
        "server_cpu_fraction_of_one_core": cpu / wall,
        "streamer_cpu_ms_per_frame": stream_cpu_ms,
        "client_fps": [c["fps"] for c in clients],
        "wire_bytes_per_frame": _mean(c["wire_bytes_per_frame"] for c in clients),
        "array_bytes_per_frame": _mean(c["array_bytes_per_frame"] for c in clients),
        "raw_vertex_bytes": 12 * topo.vertex_count,
        "cpu_count": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0],
        "physics_nice": args.nice,
        "physics_nice_refused": getattr(loop, "nice_refused", None),
        **{f"mesh_node_{k}": v for k, v in comparison.items()},
        **samples["budget"],
    }
    ok = (
        result["missed_fraction"] < 0.01
        and abs(result["physics_hz"] - 100) < 2
        and min(result["client_fps"], default=30) >= 30
    )
    result["targets_met"] = bool(ok)
    for k, v in result.items():
        if isinstance(v, float):
            v = round(v, 4)
        elif isinstance(v, list):
            v = [round(x, 1) for x in v]
        print(f"{k:32s} {v}")
    for role, top in samples.get("profile", {}).items():
        print(f"where {role} is (sampled):")
        for where, share in top:
            print(f"    {share:6.3f}  {where}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
