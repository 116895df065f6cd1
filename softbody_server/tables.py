"""Reading a parsed TOML file: the checks every section shares, each message naming the file.

:class:`Reader` is used by the scene parser (:mod:`softbody_server.scene`) and the collision
sections (:mod:`softbody_server.collision_scene`); the values themselves go through the one set
of validators in :mod:`softbody_server.params` (``number``, ``vector``, ``boolean``, the schema).
"""

from __future__ import annotations

from typing import Any

from softbody_server import params
from softbody_server.errors import UserError

#: the range of a position, an offset, a selector bound [m]
COORD = {"lo": -params.MAX_COORDINATE, "hi": params.MAX_COORDINATE}


class Reader:
    """One file (``where``: its name in every message) being read table by table."""

    def __init__(self, where: str):
        self.where = where

    def fail(self, key: str, problem: str):
        raise UserError(f"{self.where}: {key}: {problem}")

    def call(self, fn, *args, **kwargs) -> Any:
        """``fn(*args, **kwargs)`` with this file named in front of its error."""
        try:
            return fn(*args, **kwargs)
        except UserError as exc:
            raise UserError(f"{self.where}: {exc}") from None

    def check(self, name: str, value: Any, key: str) -> Any:
        """``value`` checked against the schema entry ``name``; the message names ``key``."""
        return self.call(params.check, name, value, key)

    def number(self, value: Any, key: str, **limits) -> float:
        return self.call(params.number, value, key, **limits)

    def vector(self, value: Any, key: str, n: int = 3, **limits) -> tuple[float, ...]:
        return self.call(params.vector, value, key, n, **limits)

    def boolean(self, value: Any, key: str) -> bool:
        return self.call(params.boolean, value, key)

    def take(self, table: Any, allowed: set[str], section: str) -> None:
        """``table`` must be a table whose keys are all in ``allowed``."""
        if not isinstance(table, dict):
            self.fail(section, "must be a table")
        for key in table:
            if key not in allowed:
                shown = key if key.replace("_", "").isalnum() else repr(key)  # one line, always
                self.fail(
                    f"{section}.{shown}" if section else shown,
                    f"unknown key (allowed: {', '.join(sorted(allowed))})",
                )
