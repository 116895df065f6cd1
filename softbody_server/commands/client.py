"""``softbody client``: the native glfw + PyOpenGL viewer.

    softbody client [--connect HOST:PORT] [--token TOKEN]      # a running ``softbody serve``
    softbody client --local [MESH | SCENE.toml]                # simulation in this process
    softbody client ... --screenshot FILE.png --frames N       # render N frames, save, exit

Keys: see :mod:`softbody_server.client.app` (F/G push/pull, H cut, X/Y press, 1-4 modes, T
texture, W/A/S/D + mouse camera, Esc quit).
"""

from __future__ import annotations

import os
from pathlib import Path

from softbody_server.assets import is_file
from softbody_server.errors import UserError

MODES = ("particles", "cubes", "springs", "mesh")
TEXTURES = ("none", "checker", "marble", "wood")


def register(sub) -> None:
    p = sub.add_parser(
        "client",
        help="native OpenGL viewer (connects to 'softbody serve', or --local)",
        description="Native OpenGL client: connects to the native endpoint of 'softbody serve' "
        "or runs the simulation in-process with --local.",
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--connect",
        metavar="HOST:PORT",
        default=None,
        help="server's native endpoint (default 127.0.0.1:8765)",
    )
    where.add_argument(
        "--local",
        nargs="?",
        const="bunny",
        default=None,
        metavar="MESH|SCENE.toml",
        help="simulate in this process (bundled mesh name, mesh file or scene; default bunny)",
    )
    p.add_argument(
        "--token",
        default=None,
        help="the server's token (default: $SOFTBODY_TOKEN, else none)",
    )
    p.add_argument("--resolution", type=int, default=None, help="--local: cells per longest side")
    p.add_argument("--mode", choices=MODES, default="mesh", help="render mode (keys 1-4)")
    p.add_argument(
        "--texture",
        default="marble",
        help=f"volume texture: {', '.join(TEXTURES)} or a .npy file (key T cycles)",
    )
    p.add_argument(
        "--texture-repeat",
        type=float,
        default=1.0,
        metavar="R",
        help="texture repeats per metre, as the browser viewer's Repeat (default 1)",
    )
    p.add_argument("--phong", action="store_true", help="per-pixel Phong shader (key P)")
    p.add_argument(
        "--no-panel",
        dest="panel",
        action="store_false",
        help="no control panel beside the view (F1 shows / hides it)",
    )
    p.add_argument("--size", default="1024x768", metavar="WxH", help="window size in pixels")
    p.add_argument("--rate", type=float, default=60.0, help="frames per second wanted [Hz]")
    p.add_argument(
        "--screenshot",
        type=Path,
        default=None,
        metavar="FILE.png",
        help="save what the window shows after --frames frames, then exit",
    )
    p.add_argument(
        "--frames",
        type=int,
        default=None,
        help="frames to draw before exiting (default 30 with --screenshot)",
    )
    p.add_argument(
        "--xvfb",
        action="store_true",
        help="draw on a private Xvfb display (automatic without $DISPLAY)",
    )
    p.set_defaults(func=run)


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UserError(f"--size {text!r}: expected WIDTHxHEIGHT, e.g. 1024x768") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise UserError(f"--size {text}: each side must be 16..8192 pixels")
    return w, h


def _address(text: str) -> str:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise UserError(f"--connect {text!r}: expected HOST:PORT, e.g. 127.0.0.1:8765")
    return text


def run(args) -> int:
    width, height = _size(args.size)
    frames = args.frames
    if frames is not None and frames < 1:
        raise UserError(f"--frames {frames}: must be at least 1")
    if args.screenshot is not None:
        if args.screenshot.suffix.lower() != ".png":
            raise UserError(f"--screenshot {args.screenshot}: must be a .png file")
        if not args.screenshot.parent.exists():
            raise UserError(f"--screenshot {args.screenshot}: folder does not exist")
        frames = frames or 30
    if not 0 < args.texture_repeat <= 64:
        raise UserError(f"--texture-repeat {args.texture_repeat:g}: must be in (0, 64]")
    if not 0 < args.rate <= 240:
        raise UserError(f"--rate {args.rate:g}: must be in (0, 240] Hz")
    if args.texture not in TEXTURES and not is_file(args.texture):
        raise UserError(
            f"--texture {args.texture!r}: not one of {', '.join(TEXTURES)} nor a .npy file"
        )
    address = _address(args.connect) if args.connect else "127.0.0.1:8765"
    token = args.token if args.token is not None else os.environ.get("SOFTBODY_TOKEN", "")
    _check_installed(args.panel)

    if args.xvfb or not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        from softbody_server.client.xvfb import virtual_display

        with virtual_display():
            return _run(args, address, token, width, height, frames)
    return _run(args, address, token, width, height, frames)


def _check_installed(panel: bool) -> None:
    """The client's packages are the ``client`` extra: say so in one line if one is missing."""
    import importlib

    wanted = ["glfw", "OpenGL"] + (["imgui_bundle"] if panel else [])
    missing = []
    for name in wanted:
        try:
            importlib.import_module(name)
        except ImportError:
            missing.append(name)
    if missing:
        raise UserError(
            f"softbody client needs {', '.join(missing)} (not installed): "
            "pip install 'softbody_server[client]'"
            + ("" if missing != ["imgui_bundle"] else ", or run it with --no-panel")
        )


def _run(args, address, token, width, height, frames) -> int:
    from softbody_server.client.app import ClientApp

    if args.local is not None:
        from softbody_server.client.sources import LocalSource

        options = {"resolution": args.resolution} if args.resolution else {}
        source = LocalSource(args.local, **options)
        title = f"softbody --local {Path(args.local).name}"
    else:
        from softbody_server.client.sources import RemoteSource

        source = RemoteSource(address, token=token, rate=args.rate)
        title = f"softbody {address}"
    try:
        app = ClientApp(
            source,
            mode=args.mode,
            texture=args.texture,
            width=width,
            height=height,
            title=title,
            panel=args.panel,
        )
    except BaseException:
        source.close()
        raise
    app.renderer.per_pixel = bool(args.phong)
    app.renderer.texture_repeat = args.texture_repeat
    try:
        app.run(frames, screenshot=args.screenshot, fps=args.rate)
    finally:
        app.close()
    if args.screenshot is not None:
        print(f"saved {args.screenshot} ({width}x{height}, {app.frame_count} frames drawn)")
    return 0
