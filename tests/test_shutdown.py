"""``softbody serve`` stops within 2 s of SIGINT (Ctrl-C) or SIGTERM (``docker stop``), with
native clients connected, exit code 0 and no traceback (issue 13, item 10).

Before: a client that had stopped reading made the endpoint's close wait 5 s (Ctrl-C took
5.3 s here), and a frame callback could hit "Event loop is closed" during the stop.
"""

from __future__ import annotations

import array
import fcntl
import os
import signal
import socket
import subprocess
import sys
import termios
import threading
import time

import pytest
from live import cpu_wait, wait_for
from websockets.sync.client import connect

from softbody_server import protocol as p

pytestmark = pytest.mark.slow

STOP_WITHIN = 2.0  # [s] from the signal to the process's exit


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _serve(native_port: int, preexec=None) -> tuple[subprocess.Popen, list[str]]:
    """Start the server (a falling cube: frames flow) and wait until it says it is ready."""
    cmd = [sys.executable, "-m", "softbody_server", "serve", "cube", "--resolution", "10",
           "--port", "0", "--native-port", str(native_port), "--log-every", "0"]  # fmt: skip
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=os.getcwd(),
        preexec_fn=preexec,
    )  # fmt: skip
    out: list[str] = []
    ready = threading.Event()

    def read_stdout():
        for line in proc.stdout:
            out.append(line)
            if "press Ctrl-C" in line:
                ready.set()

    threading.Thread(target=read_stdout, daemon=True).start()
    if not ready.wait(120):
        proc.kill()
        raise AssertionError("server did not start:\n" + "".join(out) + proc.stderr.read())
    return proc, out


def _flowing(ws, received: dict, reads: bool) -> bool:
    """A reading client has had frames; one that does not read has 64 KiB waiting unread."""
    if reads:
        return received[ws] >= 20
    pending = array.array("i", [0])
    fcntl.ioctl(ws.socket.fileno(), termios.FIONREAD, pending)
    return pending[0] >= 64 * 1024


def _exited(proc: subprocess.Popen, timeout: float) -> float | None:
    """Wait until ``proc`` has exited, leaving it a zombie (not reaped: its ``/proc`` entry
    still holds its scheduler figures); the ``perf_counter`` time it was seen to exit, or None
    after ``timeout`` s."""
    seen: list[float] = []
    done = threading.Event()

    def wait():
        try:
            os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOWAIT)
        except ChildProcessError:  # reaped already (killed after the timeout)
            return
        seen.append(time.perf_counter())
        done.set()

    threading.Thread(target=wait, daemon=True).start()
    return seen[0] if done.wait(timeout) else None


@pytest.mark.parametrize(
    "sig, reads, preexec",
    [
        (signal.SIGINT, True, None),
        (signal.SIGINT, False, None),
        (signal.SIGTERM, True, None),
        # started with SIGINT ignored, as `softbody serve &` in a script is: it stops anyway
        (signal.SIGINT, True, _ignore_sigint),
    ],
    ids=["sigint-reading-client", "sigint-client-not-reading", "sigterm-reading-client",
         "sigint-inherited-ignored"],
)  # fmt: skip
def test_serve_stops_within_2_s_with_native_clients(sig, reads, preexec):
    port = _free_port()
    proc, out = _serve(port, preexec)
    clients, stop, received = [], threading.Event(), {}
    try:
        for _ in range(2):
            ws = connect(f"ws://127.0.0.1:{port}", max_size=None, compression=None, max_queue=1)
            ws.send(p.encode(p.Hello(protocol=p.PROTOCOL_VERSION, rate=240.0,
                                     outputs=("positions", "particle_stress", "spring_stress",
                                              "mesh"))))  # fmt: skip
            assert p.decode(ws.recv(timeout=20), sender="server").type == "welcome"
            clients.append(ws)
            received[ws] = 0
            if reads:

                def read(ws=ws):
                    while not stop.is_set():
                        try:
                            ws.recv(timeout=1)
                            received[ws] += 1
                        except TimeoutError:
                            continue  # a loaded server is slow: keep reading
                        except Exception:  # closed by the server's shutdown
                            return

                threading.Thread(target=read, daemon=True).start()
        # frames flow: the reading clients get them, a client that does not read has its
        # socket filled (waited for, not a fixed time: a loaded server streams slowly)
        wait_for(lambda: all(_flowing(ws, received, reads) for ws in clients), 120, "frames")

        waited0 = cpu_wait(proc.pid)
        t0 = time.perf_counter()
        proc.send_signal(sig)
        exited = _exited(proc, timeout=15)
        if exited is None:
            proc.kill()
            proc.wait()
            pytest.fail(f"serve still running 15 s after {sig.name}")
        took = exited - t0
        # The zombie's final figure: how long its main thread waited for a CPU meanwhile.
        waited = cpu_wait(proc.pid) - waited0
        proc.wait()
        stderr = proc.stderr.read()
    finally:
        stop.set()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for ws in clients:
            ws.socket.close()
    print(f"{sig.name}: exit after {took:.3f} s, {waited:.3f} s of it waiting for a CPU")
    # The bound is the product's contract, on the time the server itself takes: what the kernel
    # kept its main thread waiting for a CPU (a loaded test machine) is not counted. On an idle
    # machine that is ~0 and this is the plain wall-clock bound.
    assert took - waited < STOP_WITHIN, (
        f"{sig.name}: exit after {took:.2f} s, {waited:.2f} s of it waiting for a CPU\n{stderr}"
    )
    assert proc.returncode == 0, stderr
    assert "Traceback" not in stderr and "Event loop is closed" not in stderr, stderr
    assert any("softbody: stopped" in line for line in out)
