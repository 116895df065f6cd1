"""One entry point: ``softbody build | run | play | bench | serve | client | study``.

Each subcommand lives in ``softbody_server/commands/<name>.py`` and exposes ``register(subparsers)``
(cheap: it only declares arguments) and sets ``func`` on its parser; heavy imports happen inside
``func``. A :class:`~softbody_server.errors.UserError` anywhere becomes one line on stderr and
exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from softbody_server import __version__
from softbody_server.errors import UserError

COMMANDS = ("build", "run", "play", "bench", "serve", "client", "study")


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="softbody",
        description="Real-time mass-spring soft bodies from any triangle mesh.",
    )
    parser.add_argument("--version", action="version", version=f"softbody {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        module = importlib.import_module(f"softbody_server.commands.{name}")
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = make_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        result = args.func(args)
    except UserError as exc:
        print(f"softbody: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return int(result or 0)


if __name__ == "__main__":
    raise SystemExit(main())
