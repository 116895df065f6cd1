"""Bytes and server CPU per frame of the ways to stream the default bunny to browsers and clients.

The default scene of ``softbody serve`` (the bundled bunny at resolution 10: 488 particles,
17,076 vertices) is kept moving by a global force swinging around (as ``bench_server.py``) and,
with ``--poke``, a strong local push every second. For each browser option a real viewer
(``ViewerApp``) streams to raw viser websocket clients in another process (the bytes a browser
receives: viser's zstd-compressed msgpack + raw arrays); the figures are over the run:

- ``plain``: every vertex of every palette part in every frame (the stream before issue 14);
- ``skinned``: one skinned mesh per palette part, bones = particles, quantised bone positions and
  key frames when the bones alone would leave the tolerance (``server/viewer/skinned.py``);
- ``skinned-f64``: the same with unrounded bone positions (what the quantisation saves);
- ``decimated`` (not streamable as is: computed here): a mesh decimated by vertex clustering to
  fit the 70 KB budget, with its distance from the full mesh at rest;
- native protocol 1 and 2: the encoded ``Frame`` of a mesh client, and the client's numpy
  embedding time.

Per option: ``wire_kb`` the websocket bytes a client received over the frames it received
(a mean: key frames and bone frames together), ``fps`` the
frames a client received per second, ``server_cpu_ms`` the server process's CPU per published
frame (physics, snapshot, streamer, viser's serialisation and sends), ``streamer_ms`` the
streamer thread's median CPU per frame, and for the skinned options the key-frame fraction and
the worst distance of what the browser shows from the full-precision mesh (% of the body size).

    python scripts/bench_stream.py                       # every option, 1 client, 12 s each
    python scripts/bench_stream.py --options plain skinned --seconds 20 --poke --csv out.csv
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

BROWSER_OPTIONS = ("plain", "skinned", "skinned-f64")
BODY_MESSAGES = {"SceneNodeUpdateMessage", "SetBonePositionMessage", "SetPositionMessage"}


async def _client(url: str, seconds: float, out: dict) -> None:
    """A raw viser client: websocket bytes of the body's updates, the updates of part 0's
    vertices (a plain frame or a key frame) and the bone messages received."""
    import asyncio

    import msgspec
    import viser
    import websockets
    import zstandard
    from bench_server import CAMERA_MESSAGE

    dctx = zstandard.ZstdDecompressor()
    wire, bones, poses, vertex_updates, first = 0, 0, 0, 0, None
    protocols = [f"viser-v{viser.__version__}"]
    connect = websockets.connect(
        url, subprotocols=protocols, max_size=None, compression=None, open_timeout=30
    )
    async with connect as ws:
        await ws.send(msgspec.msgpack.encode(CAMERA_MESSAGE))
        deadline = time.perf_counter() + seconds + 3.0
        while time.perf_counter() < deadline:
            try:
                raw = await asyncio.wait_for(ws.recv(), timeout=1.0)
            except TimeoutError:
                continue
            now = time.perf_counter()
            n_inner = int.from_bytes(raw[0:8], "little")
            n_comp = int.from_bytes(raw[8:16], "little")
            batch = msgspec.msgpack.decode(
                dctx.decompress(raw[16 : 16 + n_comp], max_output_size=n_inner)
            )
            body = [m for m in batch["messages"] if m.get("type") in BODY_MESSAGES
                    and str(m.get("name", "")).startswith("/body/")]  # fmt: skip
            if not body:
                continue
            if first is None:
                first = now + 3.0  # skip the first 3 s (scene backlog, warm-up)
            if now < first:
                continue
            if now > first + seconds:
                break
            wire += len(raw)
            bones += sum(m["type"] == "SetBonePositionMessage" for m in body)
            # a frame: the mesh's node pose (skinned: every frame; the chunks' parent, or part 0
            # before chunks) or part 0's vertices (plain); a key: a frame re-sending vertices
            framing = [m for m in body if m["name"] in ("/body/mesh", "/body/mesh/0")]
            poses += sum(m["type"] == "SetPositionMessage" for m in framing)
            updates = [m.get("updates", {}) for m in body if m["type"] == "SceneNodeUpdateMessage"]
            vertex_updates += any("vertices" in u for u in updates)
    out.update(seconds=seconds, wire_bytes=wire, bone_messages=bones,
               part0_updates=poses or vertex_updates, key_updates=vertex_updates)  # fmt: skip


def run_clients(url: str, count: int, seconds: float) -> list[dict]:
    import asyncio

    results = [dict() for _ in range(count)]

    async def main():
        await asyncio.gather(*(_client(url, seconds, r) for r in results))

    asyncio.run(main())
    return results


def _viewer_run(option: str, args) -> dict:
    """One browser option: a real viewer, raw clients in a subprocess; returns the figures."""
    from softbody_server.runtime import commands
    from softbody_server.runtime.builder import default_builder, warm_up
    from softbody_server.runtime.loop import SimulationLoop
    from softbody_server.server.viewer import ViewerApp, nodes, skinned

    sim = default_builder("bunny", resolution=args.resolution)
    warm_up(sim)
    skinned.QUANTUM_BITS = 40 if option == "skinned-f64" else args.quantum_bits
    skinned.BONE_BUDGET = args.bone_budget
    loop = SimulationLoop(sim, log_every=0)
    nodes.MESH_STREAM = "plain" if option == "plain" else "skinned"  # every view's BodyNodes
    app = ViewerApp(loop, port=0, source="bunny", resolution=args.resolution)
    loop.start()
    proc = subprocess.Popen(
        [sys.executable, __file__, "--client-only",
         f"ws://127.0.0.1:{app.port}", str(args.clients), str(args.seconds)],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    strength = 0.3 * float(sim.params.force_strength)
    start = time.perf_counter()
    samples: dict = {}
    last_poke = 0.0
    while proc.poll() is None:
        t = time.perf_counter() - start
        angle = 2.0 * np.pi * t / 1.5
        loop.send(commands.SetGlobalForce(strength * np.array([np.cos(angle), 0.6, np.sin(angle)])))
        if args.poke and t - last_poke > 1.0:
            last_poke = t
            top = loop.submit(lambda s: np.argsort(-np.asarray(s.positions)[:, 1])[:8]).result(5)
            loop.send(commands.local_force(top, np.array([0.0, -1.0, 0.0]), args.poke_strength))
        elif args.poke and t - last_poke > 0.3:
            loop.send(commands.ClearLocalForce())
        if not samples and t > 3.0:
            samples.update(t0=time.perf_counter(), cpu0=time.process_time(), pub0=loop._published)
        if "t1" not in samples and samples and t > 3.0 + args.seconds:
            samples.update(t1=time.perf_counter(), cpu1=time.process_time(), pub1=loop._published)
            samples["streamer_ms"] = app.stream.cpu_ms
        time.sleep(0.1)
    clients = json.loads(proc.stdout.read())
    mesh_nodes = [n for n in app.shared_view.nodes.shown if hasattr(n, "key_frames")]
    app.stop()
    loop.stop()
    published = samples["pub1"] - samples["pub0"]
    mesh_nodes = mesh_nodes[0] if mesh_nodes else None
    per_frame = mesh_nodes.bone_messages / max(app.stream.frames, 1) if mesh_nodes else 0
    received = [c["part0_updates"] for c in clients]  # frames each client received
    out = {
        "option": option,
        "wire_kb": float(np.mean([c["wire_bytes"] / max(c["part0_updates"], 1) for c in clients]))
        / 1e3,
        "fps": float(np.min(received)) / args.seconds,
        "server_cpu_ms": 1e3 * (samples["cpu1"] - samples["cpu0"]) / max(published, 1),
        "streamer_ms": samples["streamer_ms"],
        "published_fps": published / (samples["t1"] - samples["t0"]),
    }
    if mesh_nodes is not None:
        node = mesh_nodes
        out["key_fraction"] = node.key_frames / max(app.stream.frames, 1)
        out["bone_messages_per_frame"] = per_frame
        out["key_causes"] = "/".join(f"{k}:{v}" for k, v in node.key_causes.items())
        # the worst vertex of every frame shown through its bones (key frames are exact)
        out["max_error_pct"] = 100 * node.max_error / node.size
    return out


def _decimated(args) -> dict:
    """The decimation option: a vertex-clustering decimation of the bunny to the 70 KB budget,
    and the full mesh's distance from it at rest (it would have to be exact while moving)."""
    import trimesh

    from softbody_server.runtime.builder import default_builder

    sim = default_builder("bunny", resolution=args.resolution)
    v = np.asarray(sim.rest_vertices, np.float64)
    f = np.asarray(sim.visible_faces())
    size = float(np.ptp(v, axis=0).max())
    budget = 70e3 / 12 / 1.15  # vertices, with ~15 % sent twice (shared by two palette parts)
    best = None
    for cells in (64, 56, 48, 40, 32, 24):
        key = np.floor(v / (size / cells)).astype(np.int64)
        _, inverse = np.unique(key, axis=0, return_inverse=True)
        inverse = inverse.ravel()
        n = inverse.max() + 1
        centres = np.zeros((n, 3))
        np.add.at(centres, inverse, v)
        centres /= np.bincount(inverse, minlength=n)[:, None]
        faces = inverse[f]
        faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2])
                      & (faces[:, 0] != faces[:, 2])]  # fmt: skip
        if n <= budget:
            mesh = trimesh.Trimesh(centres, faces, process=False)
            _, dist, _ = trimesh.proximity.closest_point(mesh, v[:: max(1, len(v) // 4000)])
            best = {"option": "decimated", "vertices": int(n), "wire_kb": 12 * n * 1.15 / 1e3,
                    "max_error_pct": 100 * float(dist.max()) / size,
                    "median_error_pct": 100 * float(np.median(dist)) / size}  # fmt: skip
            break
    return best or {"option": "decimated"}


def _native(args) -> list[dict]:
    """Protocol 1 vs 2 bytes of a mesh client's frame, and the client's embedding time."""
    from softbody_server import protocol as p
    from softbody_server.runtime.attachment import Embedder
    from softbody_server.runtime.builder import default_builder
    from softbody_server.runtime.frames import topology_of

    sim = default_builder("bunny", resolution=args.resolution)
    for _ in range(30):
        sim.step()
    topo = topology_of(sim, 1)
    positions = np.asarray(sim.positions, np.float32)
    stress = np.asarray(sim.particle_stress(), np.float32)
    v2 = len(p.encode(p.Frame(seq=1, time=0.0, topology_version=1, positions=positions,
                              particle_stress=stress)))  # fmt: skip
    vertices = 24 * topo.vertex_count  # protocol 1 added mesh_vertices + mesh_normals (float32)
    header = 120  # their two "_arrays" entries in the JSON header
    embedder = Embedder(topo.attachment)
    embedder(positions)
    times = []
    for _ in range(20):
        t0 = time.perf_counter()
        embedder(positions)
        times.append(1e3 * (time.perf_counter() - t0))
    return [
        {"option": "native protocol 1 (mesh client)", "wire_kb": (v2 + vertices + header) / 1e3},
        {
            "option": "native protocol 2 (mesh client)",
            "wire_kb": v2 / 1e3,
            "client_embed_ms": float(np.median(times)),
        },  # fmt: skip
    ]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--options", nargs="+", default=[*BROWSER_OPTIONS, "decimated", "native"])
    ap.add_argument("--seconds", type=float, default=12.0)
    ap.add_argument("--clients", type=int, default=1)
    ap.add_argument("--resolution", type=int, default=10)
    ap.add_argument("--quantum-bits", type=int, default=12)
    ap.add_argument("--bone-budget", type=int, default=600, help="skinned.BONE_BUDGET")
    ap.add_argument("--poke", action="store_true", help="also push the top down every second")
    ap.add_argument("--poke-strength", type=float, default=10.0, help="[N] per pushed particle")
    ap.add_argument("--csv", default=None)
    ap.add_argument("--client-only", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.client_only:
        url, n, seconds = args.client_only
        print(json.dumps(run_clients(url, int(n), float(seconds))))
        return 0
    rows = []
    for option in args.options:
        if option in BROWSER_OPTIONS:
            rows.append(_viewer_run(option, args))
        elif option == "decimated":
            rows.append(_decimated(args))
        elif option == "native":
            rows.extend(_native(args))
        else:
            raise SystemExit(f"unknown option {option!r}")
        print(json.dumps({k: round(v, 3) if isinstance(v, float) else v
                          for k, v in rows[-1].items()}), flush=True)  # fmt: skip
    keys = sorted({k for r in rows for k in r}, key=lambda k: (k != "option", k))
    print("\n| " + " | ".join(keys) + " |\n|" + "---|" * len(keys))
    for r in rows:
        cells = [f"{r[k]:.3g}" if isinstance(r.get(k), float) else str(r.get(k, "")) for k in keys]
        print("| " + " | ".join(cells) + " |")
    if args.csv:
        with open(args.csv, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=keys)
            writer.writeheader()
            writer.writerows(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
