"""The first `softbody serve` on a machine compiles the kernels (about 10 s): it says so, in the
terminal and on the page, which is up meanwhile, and gives the duration.

A real server process with an empty numba cache (``NUMBA_CACHE_DIR``: a fresh folder, as on a
new machine), and a websocket client speaking viser's protocol that connects while it compiles.
"""

from __future__ import annotations

import asyncio
import os
import socket
import subprocess
import sys
import threading
import time

import pytest

pytestmark = pytest.mark.slow


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _page_texts(port: int, found: list[str], stop: threading.Event) -> None:
    """Everything the page is sent, as text, until ``stop``."""
    import msgspec
    import viser
    import websockets
    import zstandard
    from test_server_app import CAMERA

    dctx = zstandard.ZstdDecompressor()
    async with websockets.connect(f"ws://127.0.0.1:{port}", max_size=None,
                                  subprotocols=[f"viser-v{viser.__version__}"]) as ws:  # fmt: skip
        await ws.send(msgspec.msgpack.encode(CAMERA))
        while not stop.is_set():
            try:
                raw = await asyncio.wait_for(ws.recv(), 0.2)
            except TimeoutError:
                continue
            except websockets.ConnectionClosed:
                return  # the server stopped (--duration)
            n, c = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
            batch = msgspec.msgpack.decode(dctx.decompress(raw[16 : 16 + c], max_output_size=n))
            found.extend(repr(m) for m in batch["messages"])


def test_first_start_says_it_is_compiling_and_for_how_long(tmp_path):
    port = _free_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    cmd = [sys.executable, "-m", "softbody_server", "serve", "cube", "--resolution", "4",
           "--port", str(port), "--native-port", "0", "--log-every", "0",
           "--duration", "1"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env, cwd=os.getcwd())  # fmt: skip
    lines: list[str] = []
    compiling = threading.Event()

    def read() -> None:
        for line in proc.stdout:
            lines.append(line)
            if "compiling kernels (first run only) ..." in line:
                compiling.set()

    threading.Thread(target=read, daemon=True).start()
    texts: list[str] = []
    stop = threading.Event()
    try:
        assert compiling.wait(120), "".join(lines)
        # The page is up while it compiles, and says so.
        page = threading.Thread(target=lambda: asyncio.run(_page_texts(port, texts, stop)))
        page.start()
        end = time.monotonic() + 60
        while not any("compiling kernels (first run only) …" in t for t in texts):
            assert time.monotonic() < end, "the page never said it was compiling"
            assert proc.poll() is None or any("ready" in x for x in lines), "".join(lines)
            time.sleep(0.1)
        proc.wait(180)
        stop.set()
        page.join(10)
    finally:
        stop.set()
        if proc.poll() is None:
            proc.kill()
    out = "".join(lines)
    assert proc.returncode == 0, out
    # The duration, once done: in the terminal, before "ready", and on the page.
    done = [x for x in lines if "compiling kernels (first run only): " in x]
    assert done and lines.index(done[0]) < next(i for i, x in enumerate(lines) if "ready" in x)
    seconds = float(done[0].split(": ")[2].split(" s")[0])
    assert seconds > 1.0, out
    assert any(f"compiling kernels (first run only): {seconds:.1f} s" in t for t in texts)
