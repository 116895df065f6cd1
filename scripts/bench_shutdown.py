"""How long ``softbody serve`` takes to exit after SIGINT / SIGTERM with native clients connected.

Each trial starts ``python -m softbody_server serve cube --resolution 10`` (a falling cube, so
frames flow), connects ``--clients`` native clients asking for every output at 240 Hz, waits
``--wait`` seconds, sends the signal and times the exit. Scenarios:

- ``reading``: the clients read everything they are sent;
- ``not-reading``: they send ``hello`` and never read (their sockets fill up);
- ``compile``: one reading client switches the integrator to implicit-euler and the signal
  comes while that kernel compiles (``--compile`` runs it with an empty numba cache, so every
  trial first compiles all kernels at start-up: about a minute each).

Prints one line per trial and the median / max per scenario::

    python scripts/bench_shutdown.py --trials 5
    python scripts/bench_shutdown.py --trials 3 --compile
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from websockets.sync.client import connect  # noqa: E402

from softbody_server import protocol as p  # noqa: E402

OUTPUTS = ("positions", "particle_stress", "spring_stress", "mesh")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def trial(scenario: str, sig: signal.Signals, clients: int, wait: float) -> tuple[float, str]:
    port = _free_port()
    env = dict(os.environ)
    if scenario == "compile":
        env["NUMBA_CACHE_DIR"] = tempfile.mkdtemp(prefix="softbody-numba-")
    cmd = [sys.executable, "-m", "softbody_server", "serve", "cube", "--resolution", "10",
           "--port", "0", "--native-port", str(port), "--log-every", "0"]  # fmt: skip
    proc = subprocess.Popen(
        cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    for line in proc.stdout:
        if "press Ctrl-C" in line:
            break
    stop = threading.Event()
    sockets = []
    for i in range(1 if scenario == "compile" else clients):
        ws = connect(f"ws://127.0.0.1:{port}", max_size=None, compression=None, max_queue=1)
        ws.send(p.encode(p.Hello(protocol=p.PROTOCOL_VERSION, rate=240.0, outputs=OUTPUTS)))
        if scenario == "compile" and i == 0:
            ws.send(p.encode(p.SetParams(changes={"integrator": "implicit-euler"})))
        if scenario != "not-reading":

            def read(ws=ws):
                try:
                    while not stop.is_set():
                        ws.recv(timeout=1)
                except Exception:
                    return

            threading.Thread(target=read, daemon=True).start()
        sockets.append(ws)
    time.sleep(0.3 if scenario == "compile" else wait)
    t0 = time.perf_counter()
    proc.send_signal(sig)
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    took = time.perf_counter() - t0
    stderr = proc.stderr.read()
    stop.set()
    for ws in sockets:
        ws.socket.close()
    note = f"rc={proc.returncode}"
    if "Traceback" in stderr:
        note += ", traceback:\n" + stderr[stderr.index("Traceback") :].rstrip()
    return took, note


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--clients", type=int, default=3)
    ap.add_argument("--wait", type=float, default=3.0, help="seconds of streaming before it")
    ap.add_argument("--signal", choices=("SIGINT", "SIGTERM"), default="SIGINT")
    ap.add_argument("--compile", action="store_true", help="also the mid-compile scenario")
    args = ap.parse_args()
    sig = signal.Signals[args.signal]
    scenarios = ["reading", "not-reading"] + (["compile"] if args.compile else [])
    results: dict[str, list[float]] = {s: [] for s in scenarios}
    for i in range(args.trials):
        for s in scenarios:  # alternated, so load changes hit every scenario alike
            took, note = trial(s, sig, args.clients, args.wait)
            results[s].append(took)
            print(f"trial {i + 1} {s:12s} {args.signal}: exit after {took:.2f} s ({note})")
    for s, times in results.items():
        print(f"{s:12s} median {statistics.median(times):.2f} s  max {max(times):.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
