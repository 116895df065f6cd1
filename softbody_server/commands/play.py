"""``softbody play FILE.viser``: serve a recording and viser's static client, nothing else.

    softbody play drop.viser [--host 127.0.0.1] [--port 8000]

A plain static file server (Python's ``http.server``) over a private folder holding viser's
client as ``index.html`` and the recording; it prints the address to open
(``http://HOST:PORT/?playbackPath=/NAME.viser``). No simulation runs. Any other static file
server does the same (see :mod:`softbody_server.record`).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from softbody_server.errors import UserError


def register(sub) -> None:
    p = sub.add_parser(
        "play",
        help="serve a .viser recording with viser's static client (no simulation)",
        description="Serve FILE.viser and viser's static client from a plain static file "
        "server and print the address that plays it in a browser.",
    )
    p.add_argument("recording", metavar="FILE.viser", help="a recording (softbody run --record)")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="port (default 8000; 0: any free)")
    p.add_argument(
        "--duration", type=float, default=None, metavar="SECONDS", help="stop after this long"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import functools
    import http.server
    import threading

    from softbody_server.record import read_recording, write_player

    path = Path(args.recording)
    if path.suffix.lower() != ".viser":
        raise UserError(f"{args.recording}: not a .viser file (an .html recording opens as it is)")
    if not path.is_file():
        raise UserError(f"{args.recording}: no such file")
    try:
        read_recording(path)
    except Exception:  # noqa: BLE001 - any decoding failure: not a recording
        raise UserError(f"{args.recording}: not a viser recording") from None
    if not 0 <= args.port < 65536:
        raise UserError(f"--port {args.port}: must be 0..65535")
    folder = Path(tempfile.mkdtemp(prefix="softbody-play-"))
    try:
        write_player(folder)
        shutil.copyfile(path, folder / path.name)

        class Quiet(http.server.SimpleHTTPRequestHandler):
            def log_message(self, *a):  # noqa: ARG002 - no request log
                pass

        handler = functools.partial(Quiet, directory=str(folder))
        try:
            httpd = http.server.ThreadingHTTPServer((args.host, args.port), handler)
        except OSError as exc:
            raise UserError(f"cannot listen on {args.host}:{args.port}: {exc.strerror}") from None
        host, port = httpd.server_address[:2]
        print(f"play it: http://{host}:{port}/?playbackPath=/{path.name}  (Ctrl-C stops)",
              flush=True)  # fmt: skip
        thread = threading.Thread(target=httpd.serve_forever, daemon=True)
        thread.start()
        try:
            if args.duration is not None:
                time.sleep(max(0.0, args.duration))
            else:
                while True:
                    time.sleep(3600)
        except KeyboardInterrupt:
            pass
        finally:
            httpd.shutdown()
            httpd.server_close()
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return 0
