"""Soak test of ``softbody serve``: a long run under steady use, RSS and frame gaps over time.

    python scripts/soak.py [--seconds 300] [--browsers 1] [--out docs/soak] [--source bunny]

Starts the server as a subprocess, connects one native client (and ``--browsers`` headless
Debian chromium pages, when chromium + playwright are installed), then for ``--seconds``: a push
every 0.3 s, a parameter change every 5 s, a reload every 30 s (issue 13's load). Samples the
server's resident memory (``/proc/PID/status`` VmRSS) every second, the gaps between frames the
native client receives, and the server's missed deadlines from its stats log lines (every 2 s).

Prints a summary (RSS at start, after the first reload cycle and at the end, the growth after
the first reload cycle, missed-deadline fraction outside reloads, the largest frame gaps) and
writes ``soak.csv`` (t, rss_mb) and ``soak.png`` under ``--out`` (if given).

Exit code 0 always; the figures are the output. A shorter version runs in the tests.
"""

from __future__ import annotations

import argparse
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

MISSED = re.compile(r"missed=(\d+) .*?skipped=(\d+)")
STEPS = re.compile(r"physics=([\d.]+)/")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


class Server:
    """``softbody serve`` in a subprocess; collects its log lines."""

    def __init__(self, source: str, port: int, native_port: int) -> None:
        cmd = [sys.executable, "-m", "softbody_server", "serve", source, "--port", str(port),
               "--native-port", str(native_port), "--log-every", "2"]  # fmt: skip
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1
        )
        self.lines: list[tuple[float, str]] = []
        self.ready = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append((time.monotonic(), line.rstrip()))
            if "http://" in line:
                self.ready.set()

    def stop(self) -> int:
        self.proc.terminate()
        try:
            return self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


def open_browsers(n: int, url: str):
    """``n`` headless chromium pages on ``url`` (or none when chromium/playwright is missing)."""
    if n <= 0 or not Path("/usr/bin/chromium").exists():
        return None, []
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        return None, []
    pw = sync_playwright().start()
    browser = pw.chromium.launch(
        executable_path="/usr/bin/chromium", args=["--use-gl=swiftshader", "--no-sandbox"]
    )
    pages = []
    for _ in range(n):
        page = browser.new_page(viewport={"width": 640, "height": 480})
        page.goto(url)
        pages.append(page)
    return (pw, browser), pages


def soak(seconds: float, *, source: str = "bunny", browsers: int = 1, out: Path | None = None,
         quiet: bool = False) -> dict:  # fmt: skip
    """Run the soak; return the figures (see the module docstring)."""
    from softbody_server.client.sources import RemoteSource

    port, native_port = free_port(), free_port()
    server = Server(source, port, native_port)
    try:
        if not server.ready.wait(120):
            raise RuntimeError("server did not start:\n" + "\n".join(t for _, t in server.lines))
        handles, pages = open_browsers(browsers, f"http://127.0.0.1:{port}")
        client = RemoteSource(f"127.0.0.1:{native_port}", outputs=("positions",), rate=50.0)
        t0 = time.monotonic()
        samples: list[tuple[float, float]] = []
        gaps: list[tuple[float, float]] = []
        reloads: list[float] = []
        last_frame, last_seq = time.monotonic(), -1
        next_push = next_param = next_reload = next_sample = 0.0
        push_on, k_high = False, False
        while (now := time.monotonic() - t0) < seconds:
            client.poll()
            f = client.frame
            if f is not None and f.seq != last_seq:
                tn = time.monotonic()
                if last_seq >= 0:
                    gaps.append((now, tn - last_frame))
                last_frame, last_seq = tn, f.seq
            if now >= next_sample:
                samples.append((now, rss_mb(server.proc.pid)))
                next_sample += 1.0
            top = client.topology
            if now >= next_push and top is not None and len(top.rest_positions):
                if push_on:
                    client.clear_local_force()
                else:
                    n = len(top.rest_positions)
                    idx = np.arange(0, n, max(1, n // 20), dtype=np.int32)
                    client.local_force(idx, np.array([0.0, -1.0, 0.0]), 2.0)
                push_on = not push_on
                next_push += 0.3
            if now >= next_param:
                k_high = not k_high
                client.set_params(stiffness=700.0 if k_high else 500.0)
                next_param += 5.0
            if now >= next_reload and now > 1.0:
                client.reload()
                reloads.append(now)
                next_reload = now + 30.0
            elif next_reload == 0.0:
                next_reload = 30.0
            time.sleep(0.005)
        client.close()
        if handles is not None:
            handles[1].close()
            handles[0].stop()
    finally:
        rc = server.stop()
    return _figures(samples, gaps, reloads, server, t0, rc, out, quiet)


def _figures(samples, gaps, reloads, server, t0, rc, out, quiet) -> dict:
    t = np.array([s[0] for s in samples])
    rss = np.array([s[1] for s in samples])
    after_first = rss[t >= (reloads[1] if len(reloads) > 1 else t[len(t) // 2])]
    base = float(after_first[:5].mean()) if after_first.size else float(rss[0])
    # missed deadlines from the stats lines, outside the 3 s after each reload
    missed = []
    for when, line in server.lines:
        m, s = MISSED.search(line), STEPS.search(line)
        if m and s:
            missed.append((when - t0, int(m.group(1))))
    outside = 0
    for (ta, ma), (tb, mb) in zip(missed, missed[1:], strict=False):
        if not any(r - 0.5 <= tb and ta <= r + 3.0 for r in reloads):
            outside += mb - ma
    duration = t[-1] if t.size else 0.0
    gap_values = np.array([g for _, g in gaps]) if gaps else np.zeros(1)
    gaps_outside = np.array(
        [g for tg, g in gaps if not any(r - 0.5 <= tg <= r + 5.0 for r in reloads)] or [0.0]
    )
    fig = {
        "seconds": float(duration),
        "reloads": len(reloads),
        "rss_start_mb": float(rss[0]) if rss.size else float("nan"),
        "rss_after_first_reload_cycle_mb": base,
        "rss_end_mb": float(rss[-1]) if rss.size else float("nan"),
        "rss_growth_after_first_cycle_mb": float(rss[-1] - base) if rss.size else float("nan"),
        "rss_max_mb": float(rss.max()) if rss.size else float("nan"),
        "missed_outside_reloads": int(outside),
        "missed_fraction_outside_reloads": outside / max(1.0, 100.0 * duration),
        "frame_gap_max_s": float(gap_values.max()),
        "frame_gap_max_outside_reloads_s": float(gaps_outside.max()),
        "frame_gap_p99_s": float(np.percentile(gap_values, 99)),
        "server_exit_code": rc,
    }
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        np.savetxt(out / "soak.csv", np.c_[t, rss], delimiter=",", header="t_s,rss_mb",
                   comments="", fmt="%.3f")  # fmt: skip
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        f, ax = plt.subplots(figsize=(7, 3.2))
        ax.plot(t, rss, lw=1.2)
        for r in reloads:
            ax.axvline(r, color="0.7", lw=0.8, ls="--")
        ax.set_xlabel("time [s] (dashed: reloads)")
        ax.set_ylabel("server RSS [MB]")
        ax.set_title("softbody serve under a push every 0.3 s, params every 5 s, reload every 30 s")
        f.tight_layout()
        f.savefig(out / "soak.png", dpi=110)
    if not quiet:
        for k, v in fig.items():
            print(f"{k:36s} {v:.3f}" if isinstance(v, float) else f"{k:36s} {v}")
    return fig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=300.0)
    ap.add_argument("--browsers", type=int, default=1)
    ap.add_argument("--source", default="bunny")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    soak(args.seconds, source=args.source, browsers=args.browsers, out=args.out)


if __name__ == "__main__":
    main()
