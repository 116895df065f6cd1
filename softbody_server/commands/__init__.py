"""Subcommands of the ``softbody`` CLI, one module each (see :mod:`softbody_server.cli`)."""


def add_size_options(parser) -> None:
    """``--grid-size G`` | ``--resolution N``: the lattice size, one or the other (build, serve)."""
    size = parser.add_mutually_exclusive_group()
    size.add_argument(
        "--grid-size", type=float, metavar="G", help="cell edge in unit-cube units (e.g. 0.1)"
    )
    size.add_argument(
        "--resolution", type=int, metavar="N", help="cells along the longest side (default 10)"
    )
