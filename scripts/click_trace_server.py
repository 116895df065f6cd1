"""``softbody`` with time stamps of a click's way through the server (for ``trace_click.py``).

Runs the command line (``python scripts/click_trace_server.py serve ...``) after wrapping, from
outside, the places a click passes: viser's websocket consumer (``received``: the click message
is decoded), the viewer's click handler (``handler``), the command applied on the simulation
thread (``applied``, with the simulated time), and each frame written into viser's scene
(``frame``, with its simulated time and the time it was taken from the loop). Each stamp is a
JSON line ``{"t": perf_counter, "kind": ...}`` in the file ``$SOFTBODY_CLICK_TRACE``
(``perf_counter`` is ``CLOCK_MONOTONIC``, the clock of every process and network namespace of
the machine, so the bench compares it with its own). Nothing of the product changes.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

_out = open(os.environ["SOFTBODY_CLICK_TRACE"], "a", buffering=1)  # noqa: SIM115
_lock = threading.Lock()


def stamp(kind: str, **fields) -> None:
    line = json.dumps({"t": time.perf_counter(), "kind": kind, **fields})
    with _lock:
        _out.write(line + "\n")


def install() -> None:
    from viser.infra import _infra

    from softbody_server.runtime import commands
    from softbody_server.server.viewer import picking, stream

    consume = _infra._message_consumer

    async def consumer(websocket, handle_message, message_class):
        def handle(message):
            if type(message).__name__ == "ScenePointerMessage":
                stamp("received")
            handle_message(message)

        await consume(websocket, handle, message_class)

    _infra._message_consumer = consumer

    apply = commands.apply

    def traced_apply(command, sim):
        out = apply(command, sim)
        if type(command).__name__ == "SetLocalForce":
            stamp("applied", sim_time=float(sim.time))
        return out

    commands.apply = traced_apply

    click = picking.ClickTools._on_scene_click

    def traced_click(self, event):
        stamp("handler")
        return click(self, event)

    picking.ClickTools._on_scene_click = traced_click

    apply_frame = stream.SceneStreamer._apply_frame

    def traced_frame(self, frame):
        t0 = time.perf_counter()
        out = apply_frame(self, frame)
        stamp("frame", sim_time=float(frame.sim_time), start=t0)
        return out

    stream.SceneStreamer._apply_frame = traced_frame


if __name__ == "__main__":
    install()
    from softbody_server.cli import main

    raise SystemExit(main())
