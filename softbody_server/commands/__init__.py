"""Subcommands of the ``softbody`` CLI, one module each (see :mod:`softbody_server.cli`)."""
