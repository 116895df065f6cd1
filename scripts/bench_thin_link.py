"""A browser and a native client watching ``softbody serve`` over a real thin link.

The link: a network namespace with a veth pair, both ends limited with ``tc qdisc ... tbf rate
20mbit``, and 20 ms each way added by a small delaying TCP proxy on this side (this kernel has no
``netem``). The server (``python -m softbody_server serve``, the default bunny) runs inside the
namespace; a real chromium (Debian's ``/usr/bin/chromium`` through playwright) and the native
client (``RemoteSource``) connect through the proxies. All traffic stays between the namespace
and this machine; everything made is removed afterwards, also on failure. Needs root.

Measured: the frames per second the browser receives while a native client swings the body
around, the bytes per frame of both, and the time from a click on the settled body (with the
push strength the server sets from the body, the page's own slider) to the first frame after
which the mesh the page holds shows the dent: the bench rebuilds the skinned mesh parts from the
websocket messages as three.js skins them; the body is still (no vertex moved 0.1 % of its size
for 0.5 s) before each click, and the push shows when a vertex moved 0.1 % of the body's size
(``click_to_frame_ms``: the push reached the page) and is visible at 0.5 %
(``click_to_visible_ms``: about 1.5 pixels; physics-bound for a weak push), counting only
messages the server sent after the press (viser stamps each with the server's
``perf_counter``, the bench's clock). Medians over several clicks. ``--loopback`` runs the
same without the namespace, shaping or delay. ``trace_click.py`` splits the time into stages.

    sudo python scripts/bench_thin_link.py                 # 20 Mbit/s, 20 ms each way
    sudo python scripts/bench_thin_link.py --loopback
    python scripts/bench_thin_link.py --rate 5mbit --delay-ms 50 --clicks 9
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
TOKEN = "thin-link-token"
CHROMIUM = "/usr/bin/chromium"
#: a frame shows a click's push when a vertex of the mesh the page shows moved this fraction of
#: the body's size since the click (above the stream's 0.08 % tolerance: the push reached the
#: page, :data:`~softbody_server.server.viewer.skinned.KEY_TOLERANCE`) ...
PUSH_SHOWN = 0.001
#: ... and is visible at this fraction (about 1.5 pixels of the bunny in the bench's view; how
#: soon depends on the push strength and the body, not only on the stream) ...
PUSH_VISIBLE = 0.005
#: ... after the shown mesh stayed within this fraction for 0.5 s before the click (a body
#: flung by an earlier click can creep at about the loop's rest speed, 1 mm/s, for a minute)
STILL = 0.001
#: [s] the frames after a click that are looked at
CLICK_WINDOW = 3.0
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--use-angle=swiftshader",
                 "--enable-unsafe-swiftshader", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]  # fmt: skip


def _ip(*args: str, check: bool = True) -> None:
    subprocess.run(["ip", *args], check=check, capture_output=True, timeout=20)


@contextlib.contextmanager
def thin_link(rate: str = "20mbit"):
    """``(namespace, server_address)``: a namespace joined to this one by a veth pair, both
    directions shaped to ``rate``; removed on exit (also after a failure)."""
    tag = os.getpid() % 100000
    ns, host_if, ns_if = f"sbthin{tag}", f"sbh{tag}", f"sbn{tag}"
    subnet = f"10.{200 + tag % 50}.{tag % 250}"
    shape = ["root", "tbf", "rate", rate, "burst", "32kbit", "latency", "50ms"]
    try:
        _ip("netns", "add", ns)
        _ip("link", "add", host_if, "type", "veth", "peer", "name", ns_if)
        _ip("link", "set", ns_if, "netns", ns)
        _ip("addr", "add", f"{subnet}.1/24", "dev", host_if)
        _ip("link", "set", host_if, "up")
        _ip("netns", "exec", ns, "ip", "addr", "add", f"{subnet}.2/24", "dev", ns_if)
        _ip("netns", "exec", ns, "ip", "link", "set", ns_if, "up")
        _ip("netns", "exec", ns, "ip", "link", "set", "lo", "up")
        subprocess.run(["tc", "qdisc", "add", "dev", host_if, *shape], check=True, timeout=20)
        _ip("netns", "exec", ns, "tc", "qdisc", "add", "dev", ns_if, *shape)
        yield ns, f"{subnet}.2"
    finally:
        _ip("link", "del", host_if, check=False)  # removes both ends of the pair
        _ip("netns", "del", ns, check=False)


def leftovers() -> list[str]:
    """Namespaces and links this module made that still exist (should be none)."""
    tag = os.getpid() % 100000
    names = subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout
    spaces = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    return [n for n in (f"sbthin{tag}", f"sbh{tag}") if n in names or n in spaces]


class DelayProxy:
    """A TCP proxy on 127.0.0.1 that forwards to ``target`` and delays every chunk by
    ``delay`` seconds in each direction (in order; nothing is dropped)."""

    def __init__(self, target: tuple[str, int], delay: float) -> None:
        self.target, self.delay = target, delay
        self.port = 0
        self._ready = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        self._ready.wait(10)

    def _run(self) -> None:
        self._loop = asyncio.new_event_loop()
        self._loop.run_until_complete(self._serve())

    async def _serve(self) -> None:
        self._stop = asyncio.Event()
        server = await asyncio.start_server(self._handle, "127.0.0.1", 0)
        self.port = server.sockets[0].getsockname()[1]
        self._ready.set()
        async with server:
            await self._stop.wait()

    async def _pump(self, reader, writer) -> None:
        queue: asyncio.Queue = asyncio.Queue()

        async def read():
            while data := await reader.read(65536):
                await queue.put((time.perf_counter() + self.delay, data))
            await queue.put((0.0, b""))

        async def write():
            while True:
                due, data = await queue.get()
                if not data:
                    break
                await asyncio.sleep(max(0.0, due - time.perf_counter()))
                writer.write(data)
                await writer.drain()
            writer.close()

        with contextlib.suppress(OSError, ConnectionError):
            await asyncio.gather(read(), write())

    async def _handle(self, reader, writer) -> None:
        try:
            up_reader, up_writer = await asyncio.open_connection(*self.target)
        except OSError:
            writer.close()
            return
        await asyncio.gather(self._pump(reader, up_writer), self._pump(up_reader, writer))

    def close(self) -> None:
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(5)


@contextlib.contextmanager
def server_process(
    namespace: str | None,
    host: str,
    *,
    http_port=8080,
    native_port=8765,
    entry: tuple[str, ...] = ("-m", "softbody_server"),
    env: dict | None = None,
    root: Path = ROOT,
):
    """``softbody serve`` (default bunny) in ``namespace`` (``None``: here); stopped on exit.
    ``entry``: what ``python`` runs (``trace_click.py``: a wrapper that time-stamps a click);
    ``env``: more environment variables; ``root``: the checkout whose server runs."""
    command = [sys.executable, *entry, "serve", "--host", host,
               "--port", str(http_port), "--native-port", str(native_port), "--token", TOKEN,
               "--quiet"]  # fmt: skip
    if namespace is not None:
        command = ["ip", "netns", "exec", namespace, *command]
    env = dict(os.environ, PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               **(env or {}))  # fmt: skip
    # the server's log goes to a file, not a pipe: a pipe that nothing reads fills at 64 KB and
    # then blocks the server's next write (a stalled streamer: "the page showed no body")
    log = tempfile.TemporaryFile("w+")
    proc = subprocess.Popen(command, cwd=root, env=env, stdout=subprocess.DEVNULL, stderr=log,
                            text=True)  # fmt: skip
    proc.log = log
    try:
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
        log.close()


def server_log(proc, chars: int = 2000) -> str:
    """The last ``chars`` of the server's log (its stderr)."""
    proc.log.flush()
    proc.log.seek(0)
    return proc.log.read()[-chars:]


def wait_http(url: str, proc, timeout: float = 120.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"the server exited: {server_log(proc)}")
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.5)
    raise RuntimeError(f"no answer from {url} within {timeout:g} s")


def _buffers(payload: bytes, c: int, lengths) -> list[np.ndarray]:
    """The raw binary buffers after a viser frame's compressed msgpack (8-byte aligned)."""
    out, offset = [], 16 + c
    for n in lengths:
        offset += (8 - offset % 8) % 8
        out.append(memoryview(payload)[offset : offset + n])
        offset += n
    return out


def _array(value, buffers):
    if isinstance(value, dict) and "__binary_index" in value:
        return np.frombuffer(buffers[value["__binary_index"]], np.dtype(value["dtype"]))
    return np.asarray(value)


#: nodes whose pose goes out in every frame: the chunks' parent (this viewer), part 0 (before)
FRAME_NODES = ("/body/mesh", "/body/mesh/0")


def _is_mesh(name: str) -> bool:
    return name == "/body/mesh" or name.startswith("/body/mesh/")


class _Pose:
    """A scene node's pose (``wxyz``, ``position``) applied to points."""

    def __init__(self) -> None:
        self.wxyz, self.position = np.array([1.0, 0, 0, 0]), np.zeros(3)

    def pose(self, points: np.ndarray) -> np.ndarray:
        from viser import transforms

        return points @ transforms.SO3(self.wxyz).as_matrix().T + self.position


class _Part:
    """What the browser holds for one skinned mesh part (three.js's skinning inputs)."""

    def __init__(self, props, buffers) -> None:
        self.vertices = _array(props["vertices"], buffers).reshape(-1, 3).astype(np.float64)
        self.index = _array(props["skin_indices"], buffers).reshape(-1, 4).astype(np.int64)
        self.weights = _array(props["skin_weights"], buffers).reshape(-1, 4).astype(np.float64)
        self.bind = _array(props["bone_positions"], buffers).reshape(-1, 3).astype(np.float64)
        self.bones = self.bind.copy()
        self.wxyz, self.position = np.array([1.0, 0, 0, 0]), np.zeros(3)

    def shown(self) -> np.ndarray:
        from viser import transforms

        local = self.vertices + np.einsum(
            "vk,vkd->vd", self.weights, (self.bones - self.bind)[self.index]
        )
        r = transforms.SO3(self.wxyz).as_matrix()
        return local @ r.T + self.position


class BrowserFrames:
    """Body frames the page's viser websocket receives: (arrival time, bytes) each; a frame is
    a websocket message that moves part 0 of the body (its node pose goes out in every frame).
    The body's skinned mesh parts are rebuilt from the messages (bind vertices, weights, bone
    and node poses, as three.js skins them), so :meth:`shown` is the mesh the page shows after
    the frames received so far; ``shown_log`` keeps ``(arrival time, shown mesh)`` while
    :attr:`record_from` is set (the click measurement: the first frame whose shown mesh moved).
    The event handler only stamps and keeps the bytes; :meth:`process` decodes them later."""

    def __init__(self) -> None:
        import zstandard

        self._dctx = zstandard.ZstdDecompressor()
        self.frames: list[tuple[float, int]] = []
        #: arrival - send time [s] of each frame (viser stamps a window with the server's
        #: perf_counter: the same monotonic clock in every namespace of this machine)
        self.latency: list[tuple[float, float]] = []
        self.parts: dict[str, _Part] = {}
        #: frames arriving after this time [s] (``None``: none) go to ``shown_log``
        self.record_from: float | None = None
        self.shown_log: list[tuple[float, np.ndarray]] = []
        #: every websocket message decoded so far: (arrival time, the server's send stamp,
        #: messages in it, bone messages among them, bytes)
        self.messages: list[tuple[float, float, int, int, int]] = []
        #: the index in :attr:`messages` of each ``shown_log`` entry
        self.shown_index: list[int] = []
        self._raw: list[tuple[float, bytes]] = []
        #: websocket messages that did not decode as viser frames: (bytes, the error), and the
        #: count of each message type decoded (what "the page showed no body" saw instead)
        self.undecoded: list[tuple[int, str]] = []
        self.types: dict[str, int] = {}
        self.parent = _Pose()

    def attach(self, page) -> None:
        page.on("websocket", lambda ws: ws.on("framereceived", self._received))

    def _received(self, payload) -> None:
        """Only the arrival time and the bytes: decoding here would delay the next events'
        time stamps on a loaded machine (see :meth:`process`)."""
        if not isinstance(payload, str):
            self._raw.append((time.perf_counter(), payload))

    def process(self) -> None:
        """Decode the messages received so far, in order."""
        import msgspec

        raw, self._raw = self._raw, []
        for now, payload in raw:
            n, c = int.from_bytes(payload[:8], "little"), int.from_bytes(payload[8:16], "little")
            try:
                batch = msgspec.msgpack.decode(
                    self._dctx.decompress(payload[16 : 16 + c], max_output_size=n)
                )
            except Exception as e:  # noqa: BLE001 - not a viser frame
                self.undecoded.append((len(payload), repr(e)[:120]))
                continue
            inner = batch["messages"]
            for m in inner:
                self.types[m.get("type", "?")] = self.types.get(m.get("type", "?"), 0) + 1
            bones = sum(m.get("type") == "SetBonePositionMessage" for m in inner)
            sent = float(batch.get("timestampSec", math.nan))
            self.messages.append((now, sent, len(inner), bones, len(payload)))
            buffers = _buffers(payload, c, batch.get("binaryBufferLengths", ()))
            body = [m for m in batch["messages"] if _is_mesh(str(m.get("name", "")))]
            for m in body:
                self._apply(m, buffers)
            if any(m["name"] in FRAME_NODES for m in body):
                self.frames.append((now, len(payload)))
                self.latency.append((now, now - float(batch.get("timestampSec", now))))
                if self.record_from is not None and now >= self.record_from:
                    self.shown_log.append((now, self.shown(process=False)))
                    self.shown_index.append(len(self.messages) - 1)

    def _apply(self, m: dict, buffers) -> None:
        kind, name = m.get("type"), m["name"]
        if name == "/body/mesh":  # the chunks' parent node: the body's rigid pose
            if kind == "SetPositionMessage":
                self.parent.position = np.asarray(m["position"], np.float64)
            elif kind == "SetOrientationMessage":
                self.parent.wxyz = np.asarray(m["wxyz"], np.float64)
            return
        if kind == "SkinnedMeshMessage":
            self.parts[name] = _Part(m["props"], buffers)
            return
        part = self.parts.get(name)
        if part is None:
            return
        if kind == "SetBonePositionMessage":
            part.bones[m["bone_index"]] = m["position"]
        elif kind == "SetPositionMessage":
            part.position = np.asarray(m["position"], np.float64)
        elif kind == "SetOrientationMessage":
            part.wxyz = np.asarray(m["wxyz"], np.float64)
        elif kind == "SceneNodeUpdateMessage":  # a key frame: new bind pose
            u = m["updates"]
            if "vertices" in u:
                part.vertices = _array(u["vertices"], buffers).reshape(-1, 3).astype(float)
            if "bone_positions" in u:
                part.bind = _array(u["bone_positions"], buffers).reshape(-1, 3).astype(float)
                part.bones = part.bind.copy()
        elif kind == "RemoveSceneNodeMessage":
            self.parts.pop(name, None)

    def shown(self, *, process: bool = True) -> np.ndarray:
        """``(N, 3)``: every part's vertices as the page shows them (parts in name order)."""
        if process:
            self.process()
        parts = [self.parts[k] for k in sorted(self.parts)]
        if not parts:
            return np.zeros((0, 3))
        return self.parent.pose(np.concatenate([p.shown() for p in parts]))

    def since(self, t: float) -> list[tuple[float, int]]:
        self.process()
        return [f for f in self.frames if f[0] > t]


def connect_native(address: str, timeout: float = 60.0):
    """A native client (``RemoteSource``, showing the mesh) once the endpoint answers."""
    from softbody_server.client.sources import RemoteSource
    from softbody_server.errors import UserError

    end = time.monotonic() + timeout
    while True:
        try:
            return RemoteSource(address, token=TOKEN, outputs=("positions", "mesh"), timeout=30)
        except UserError:
            if time.monotonic() > end:
                raise
            time.sleep(1.0)


def moved(shown: np.ndarray, ref: np.ndarray) -> float:
    """[m] the largest distance of a vertex of ``shown`` from where ``ref`` had it (inf when
    the parts changed)."""
    if not len(shown) or len(shown) != len(ref):
        return math.inf
    return float(np.sqrt(np.einsum("vd,vd->v", shown - ref, shown - ref).max()))


def settle(page, frames: BrowserFrames, size: float, timeout: float = 60.0) -> None:
    """Wait until the mesh the page shows stays within :data:`STILL` of the body's size for
    0.5 s, or no frame came for 0.5 s (the loop streams nothing at rest): the last click's
    motion is over, so no settling message can pass for a push."""
    end = time.perf_counter() + timeout
    ref, since = frames.shown(), time.perf_counter()
    largest = 0.0
    while time.perf_counter() < end:
        page.wait_for_timeout(100)
        now, t = frames.shown(), time.perf_counter()  # shown(): decodes what came
        if frames.frames and t - frames.frames[-1][0] > 0.5 and moved(now, ref) < math.inf:
            return  # the loop stopped streaming: the body is at rest
        step = moved(now, ref)
        if step > STILL * size:
            largest = max(largest, step) if step < math.inf else largest
            ref, since = now, t
        elif t - since > 0.5:
            return
    if not frames.parts:
        raise AssertionError(
            f"the page showed no body for {timeout:g} s ({len(frames.messages)} websocket "
            f"messages decoded, {len(frames.undecoded)} not: {frames.undecoded[:3]}; message "
            f"types {sorted(frames.types.items())})"
        )
    raise AssertionError(
        f"the body kept moving for {timeout:g} s ({len(frames.frames)} frames, "
        f"{len(frames.parts)} parts, largest move {1e3 * largest:.2f} mm in 0.1 s)"
    )


def measure(page, frames: BrowserFrames, source, *, seconds: float, clicks: int) -> dict:
    """The click latency: from a click on the body (in the middle of the view, where it
    starts), with the body-set push strength (the page's own slider, as a user clicks it),
    once it is still (:func:`settle`), to the first frame the page receives after which its
    shown mesh moved :data:`PUSH_SHOWN` (and :data:`PUSH_VISIBLE`) of the body's size; then
    the browser's frame rate while the native client swings the body around."""
    box = page.locator("canvas").first.bounding_box()
    out: dict = {}
    latencies, visible, dents = [], [], []
    for _ in range(clicks):
        shown = frames.shown()
        size = float(np.ptp(shown, axis=0).max()) if len(shown) else 1.0
        settle(page, frames, size)
        ref = frames.shown()
        t_click = time.perf_counter()
        frames.shown_log, frames.shown_index, frames.record_from = [], [], t_click
        page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
        page.wait_for_timeout(CLICK_WINDOW * 1e3)
        frames.process()
        frames.record_from = None
        # a message the server sent before the press cannot show the push (a body still
        # settling): the server stamps it with the bench's clock (CLOCK_MONOTONIC)
        log = [(t, moved(m, ref) / size)
               for (t, m), i in zip(frames.shown_log, frames.shown_index, strict=True)
               if len(m) == len(ref) and frames.messages[i][1] >= t_click]  # fmt: skip
        first = next((t for t, d in log if d >= PUSH_SHOWN), None)
        if first is None:
            raise AssertionError(f"no frame showed the push within {CLICK_WINDOW:g} s of a click")
        latencies.append(1e3 * (first - t_click))
        seen = next((t for t, d in log if d >= PUSH_VISIBLE), None)
        visible.append(1e3 * (seen - t_click) if seen is not None else math.inf)
        dents.append(max(d for _, d in log))
    out["click_patch_moved_peak_percent"] = [round(100 * d, 2) for d in dents]
    out["click_to_visible_ms"] = visible
    out["click_to_visible_ms_median"] = statistics.median(visible)
    strength = 0.3
    t0 = time.perf_counter()
    native0 = (source.frames_received, source.bytes_received)
    while time.perf_counter() - t0 < seconds + 2.0:
        angle = 2.0 * np.pi * (time.perf_counter() - t0) / 1.5
        source.global_force(strength * np.array([np.cos(angle), 0.6, np.sin(angle)]))
        page.wait_for_timeout(100)
    span = [f for f in frames.since(t0 + 2.0) if f[0] < t0 + 2.0 + seconds]
    native = (source.frames_received - native0[0], source.bytes_received - native0[1])
    source.global_force(np.zeros(3))
    frames.process()
    lag = [dt for t, dt in frames.latency if t0 + 2.0 < t < t0 + 2.0 + seconds]
    third = max(len(lag) // 3, 1)
    out["browser_latency_ms_first_third"] = 1e3 * statistics.median(lag[:third]) if lag else None
    out["browser_latency_ms_last_third"] = 1e3 * statistics.median(lag[-third:]) if lag else None
    out["browser_fps"] = len(span) / seconds
    out["browser_kb_per_frame"] = sum(b for _, b in span) / max(len(span), 1) / 1e3
    out["native_fps"] = native[0] / (seconds + 2.0)
    out["native_kb_per_frame"] = native[1] / max(native[0], 1) / 1e3
    out["click_to_frame_ms"] = latencies
    out["click_to_frame_ms_median"] = statistics.median(latencies) if latencies else None
    return out


def run(
    *, loopback: bool, rate: str, delay_ms: float, seconds: float, clicks: int, root: Path = ROOT
) -> dict:
    from playwright.sync_api import sync_playwright

    link = contextlib.nullcontext((None, "127.0.0.1")) if loopback else thin_link(rate)
    with link as (namespace, host):
        base = 20000 + 2 * (os.getpid() % 5000)
        http_port, native_port = (base, base + 1) if loopback else (8080, 8765)
        with server_process(namespace, host, http_port=http_port, native_port=native_port,
                            root=root) as proc:  # fmt: skip
            delay = 0.0 if loopback else delay_ms / 1e3
            proxies = [DelayProxy((host, http_port), delay), DelayProxy((host, native_port), delay)]
            try:
                wait_http(f"http://127.0.0.1:{proxies[0].port}/", proc)
                source = connect_native(f"127.0.0.1:{proxies[1].port}")
                try:
                    with sync_playwright() as pw:
                        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
                        try:
                            page = browser.new_page(viewport={"width": 900, "height": 600})
                            frames = BrowserFrames()
                            frames.attach(page)
                            page.goto(f"http://127.0.0.1:{proxies[0].port}/", timeout=90_000)
                            page.locator("canvas").first.wait_for(timeout=60_000)
                            end = time.perf_counter() + 60
                            while not (frames.since(0.0) and frames.parts):
                                if time.perf_counter() > end:
                                    break
                                page.wait_for_timeout(200)
                            out = measure(page, frames, source, seconds=seconds, clicks=clicks)
                        finally:
                            browser.close()
                finally:
                    source.close()
            finally:
                for proxy in proxies:
                    proxy.close()
    out.update(link="loopback" if loopback else f"{rate}, {delay_ms:g} ms each way",
               server_root=str(root), load=os.getloadavg(),
               mesh_stream=os.environ.get("SOFTBODY_MESH_STREAM", "skinned"))  # fmt: skip
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--loopback", action="store_true")
    ap.add_argument("--rate", default="20mbit")
    ap.add_argument("--delay-ms", type=float, default=20.0)
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--clicks", type=int, default=7, help="0 with --mesh-stream plain")
    ap.add_argument("--mesh-stream", choices=("skinned", "plain"), default="skinned")
    ap.add_argument(
        "--server-root",
        type=Path,
        default=ROOT,
        help="the checkout whose server runs (an old one: before/after figures)",
    )
    args = ap.parse_args()
    os.environ["SOFTBODY_MESH_STREAM"] = args.mesh_stream  # the server process reads it
    out = run(loopback=args.loopback, rate=args.rate, delay_ms=args.delay_ms,
              seconds=args.seconds, clicks=args.clicks, root=args.server_root)  # fmt: skip
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
