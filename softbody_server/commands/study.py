"""``softbody study``: placeholder until its issue lands."""

from softbody_server.errors import UserError


def register(sub) -> None:
    p = sub.add_parser("study", help="(not yet available)")
    p.set_defaults(func=run)


def run(args) -> int:
    raise UserError("'study' is not available yet")
