"""``softbody run``: placeholder until its issue lands."""

from softbody_server.errors import UserError


def register(sub) -> None:
    p = sub.add_parser("run", help="(not yet available)")
    p.set_defaults(func=run)


def run(args) -> int:
    raise UserError("'run' is not available yet")
