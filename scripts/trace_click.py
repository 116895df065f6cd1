"""Where a click's time goes, stage by stage, in a real chromium (``bench_thin_link.py``'s setup).

The server runs under ``click_trace_server.py`` (time stamps of the click message decoded, the
handler, the push applied, each frame written into the scene). The page gets an init script
that stamps, on its main thread, the pointer events, the click message handed to viser's
websocket worker, each message batch the worker hands back, and every animation frame (viser
renders on demand, inside ``requestAnimationFrame``: the messages are applied and the scene
drawn there). The bench stamps the press (``page.mouse.click``) and the websocket messages as
playwright reports them, rebuilds the mesh the page holds from them (``BrowserFrames``) and
takes the first one that shows the push (a vertex moved 0.1 % of the body's size). The page's
clock is mapped to the bench's by the shortest of several ``performance.now()`` round trips;
the server's ``perf_counter`` is the bench's clock (``CLOCK_MONOTONIC``).

Stages (ms after the press, medians over the clicks):
  pointerdown, pointerup     the page sees the press and the release
  posted                     the click message handed to the websocket worker
  received                   the server decoded it
  handler                    the viewer's click callback runs
  applied                    the push is set on the simulation thread
  frame_taken, frame_applied the streamer starts and ends writing the first frame stepped with
                             the push into viser's scene (the new viewer sends it before the end)
  frame_sent                 viser stamps the websocket message that carries it
  frame_bench                playwright reports that message (the bench's click_to_frame)
  frame_page                 the worker hands it to the page's main thread
  rendered                   the end of the first animation frame after that (drawn)

    python scripts/trace_click.py --loopback --clicks 7
    python scripts/trace_click.py --clicks 7              # 20 Mbit/s, 20 ms each way (root)
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_thin_link as bench  # noqa: E402

PAGE_TRACE = """
(() => {
  const T = (window.__clickTrace = { down: [], up: [], posted: [], batch: [], raf: [],
                                     link: [], types: {} });
  for (const C of [window.WebGLRenderingContext, window.WebGL2RenderingContext]) {
    if (!C) continue;
    const link = C.prototype.linkProgram;
    C.prototype.linkProgram = function (p) {
      T.link.push(performance.now());
      return link.call(this, p);
    };
  }
  addEventListener("pointerdown", () => T.down.push(performance.now()), true);
  addEventListener("pointerup", () => T.up.push(performance.now()), true);
  const NativeWorker = window.Worker;
  function TracedWorker(...args) {
    const w = new NativeWorker(...args);
    const post = w.postMessage.bind(w);
    w.postMessage = (data, transfer) => {
      if (data && data.type === "send" && data.message &&
          data.message.type === "ScenePointerMessage") T.posted.push(performance.now());
      return transfer === undefined ? post(data) : post(data, transfer);
    };
    w.addEventListener("message", (ev) => {
      const d = ev.data;
      if (!d || d.type !== "message_batch") return;
      let bones = 0;
      for (const m of d.messages) {
        if (m.type === "SetBonePositionMessage") bones++;
        T.types[m.type] = (T.types[m.type] || 0) + 1;
      }
      T.batch.push([performance.now(), d.messages.length, bones]);
    });
    return w;
  }
  TracedWorker.prototype = NativeWorker.prototype;
  window.Worker = TracedWorker;
  const raf = window.requestAnimationFrame.bind(window);
  window.requestAnimationFrame = (cb) => raf((ts) => {
    const s = performance.now();
    try { cb(ts); } finally { T.raf.push([s, performance.now()]); }
  });
})();
"""

STAGES = ("pointerdown", "pointerup", "posted", "received", "handler", "applied", "frame_taken",
          "frame_applied", "frame_sent", "frame_bench", "frame_page", "rendered")  # fmt: skip


def page_offset(page, rounds: int = 15) -> float:
    """[s] bench clock minus the page's ``performance.now()`` clock."""
    best = (math.inf, 0.0)
    for _ in range(rounds):
        t0 = time.perf_counter()
        p = page.evaluate("performance.now()") / 1e3
        t1 = time.perf_counter()
        best = min(best, (t1 - t0, (t0 + t1) / 2 - p))
    return best[1]


def read_server(path: Path) -> list[dict]:
    with contextlib.suppress(FileNotFoundError):
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return []


def first_after(values, t: float):
    return next((v for v in values if v >= t), None)


def one_click(page, frames, size: float, trace_path: Path) -> dict:
    """One click's stage times [ms after the press] (``None`` where a stage was not seen)."""
    box = page.locator("canvas").first.bounding_box()
    bench.settle(page, frames, size)
    ref = frames.shown()
    offset = page_offset(page)
    t_click = time.perf_counter()
    frames.shown_log, frames.shown_index, frames.record_from = [], [], t_click
    page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.wait_for_timeout(bench.CLICK_WINDOW * 1e3)
    frames.process()
    frames.record_from = None
    trace = page.evaluate("window.__clickTrace")
    server = read_server(trace_path)
    out: dict = {}

    def page_time(values):
        return [v / 1e3 + offset for v in values]

    def put(name, t):
        out[name] = None if t is None else 1e3 * (t - t_click)

    put("pointerdown", first_after(page_time(trace["down"]), t_click - 0.05))
    put("pointerup", first_after(page_time(trace["up"]), t_click - 0.05))
    put("posted", first_after(page_time(trace["posted"]), t_click - 0.05))
    for kind in ("received", "handler"):
        put(kind, first_after([s["t"] for s in server if s["kind"] == kind], t_click - 0.05))
    applied = next((s for s in server if s["kind"] == "applied" and s["t"] >= t_click), None)
    put("applied", applied["t"] if applied else None)
    if applied is not None:
        later = applied["sim_time"]
        pushed = [s for s in server if s["kind"] == "frame" and s["sim_time"] > later]
        put("frame_taken", pushed[0]["start"] if pushed else None)
        put("frame_applied", pushed[0]["t"] if pushed else None)
    shown = next(
        (i for (t, m), i in zip(frames.shown_log, frames.shown_index, strict=True)
         if len(m) == len(ref) and bench.moved(m, ref) >= bench.PUSH_SHOWN * size),
        None,
    )  # fmt: skip
    if shown is not None:
        arrival, sent, n, bones, _ = frames.messages[shown]
        # what the server sent from the pushed frame up to the one that showed it
        since = [m for m in frames.messages[: shown + 1] if m[1] >= applied["t"]] if applied else []
        out["push_messages"] = len(since)
        out["push_kbytes"] = round(sum(m[4] for m in since) / 1e3, 1)
        put("frame_sent", sent)
        if out.get("frame_taken") is not None and out["frame_sent"] < out["frame_taken"]:
            out["moved_before_the_push"] = True  # the body had not settled: not the push
        put("frame_bench", arrival)
        # the page's batch with the same message counts, nearest in time
        same = [t / 1e3 + offset for t, m, b in trace["batch"] if (m, b) == (n, bones)]
        if same:
            t_page = min(same, key=lambda t: abs(t - arrival))
            put("frame_page", t_page)
            drawn = [e for s, e in trace["raf"] if s / 1e3 + offset >= t_page]
            put("rendered", drawn[0] / 1e3 + offset if drawn else None)
            out["page_minus_bench_ms"] = round(1e3 * (t_page - arrival), 1)
    return out


def run(
    *,
    loopback: bool,
    rate: str,
    delay_ms: float,
    clicks: int,
    viewport,
    server_root: Path | None = None,
) -> dict:
    from playwright.sync_api import sync_playwright

    link = contextlib.nullcontext((None, "127.0.0.1")) if loopback else bench.thin_link(rate)
    trace_path = Path(tempfile.mkdtemp(prefix="click-trace-")) / "server.jsonl"
    root = Path(server_root) if server_root else Path(__file__).resolve().parent.parent
    entry = (str(root / "scripts" / "click_trace_server.py"),)
    with link as (namespace, host):
        base = 21000 + 2 * (os.getpid() % 4000)
        http_port, native_port = (base, base + 1) if loopback else (8080, 8765)
        with bench.server_process(namespace, host, http_port=http_port, native_port=native_port,
                                  entry=entry, env={"SOFTBODY_CLICK_TRACE": str(trace_path)},
                                  root=root) as proc:  # fmt: skip
            delay = 0.0 if loopback else delay_ms / 1e3
            proxy = bench.DelayProxy((host, http_port), delay)
            try:
                bench.wait_http(f"http://127.0.0.1:{proxy.port}/", proc)
                with sync_playwright() as pw:
                    browser = pw.chromium.launch(executable_path=bench.CHROMIUM,
                                                 args=bench.CHROMIUM_ARGS)  # fmt: skip
                    try:
                        page = browser.new_page(viewport=viewport)
                        page.add_init_script(PAGE_TRACE)
                        frames = bench.BrowserFrames()
                        frames.attach(page)
                        page.goto(f"http://127.0.0.1:{proxy.port}/", timeout=90_000)
                        page.locator("canvas").first.wait_for(timeout=60_000)
                        end = time.perf_counter() + 60
                        while not (frames.since(0.0) and frames.parts):
                            if time.perf_counter() > end:
                                raise AssertionError("the page showed no body within 60 s")
                            page.wait_for_timeout(200)
                        shown = frames.shown()
                        size = float(np.ptp(shown, axis=0).max())
                        rows = [one_click(page, frames, size, trace_path) for _ in range(clicks)]
                        info = page.evaluate(
                            "(() => { const c = [...document.querySelectorAll('canvas')].sort("
                            "(a, b) => b.width * b.height - a.width * a.height)[0];"
                            " return [c.width, c.height, window.devicePixelRatio]; })()"
                        )
                    finally:
                        browser.close()
            finally:
                proxy.close()
    medians = {}
    for stage in STAGES:
        values = [r[stage] for r in rows if r.get(stage) is not None]
        medians[stage] = round(statistics.median(values), 1) if values else None
    return {
        "link": "loopback" if loopback else f"{rate}, {delay_ms:g} ms each way",
        "load": os.getloadavg(),
        "canvas_px_and_dpr": info,
        "median_ms_after_press": medians,
        "clicks": [
            {k: (round(v, 1) if isinstance(v, float) else v) for k, v in r.items()} for r in rows
        ],  # fmt: skip
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--loopback", action="store_true")
    ap.add_argument("--rate", default="20mbit")
    ap.add_argument("--delay-ms", type=float, default=20.0)
    ap.add_argument("--clicks", type=int, default=7)
    ap.add_argument("--width", type=int, default=900)
    ap.add_argument("--height", type=int, default=600)
    ap.add_argument(
        "--server-root",
        default=None,
        help="a checkout whose server to trace (its scripts/click_trace_server.py)",
    )
    args = ap.parse_args()
    out = run(loopback=args.loopback, rate=args.rate, delay_ms=args.delay_ms, clicks=args.clicks,
              viewport={"width": args.width, "height": args.height},
              server_root=args.server_root)  # fmt: skip
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
