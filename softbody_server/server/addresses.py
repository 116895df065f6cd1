"""Which bind addresses only this machine can reach (one rule for every endpoint)."""

from __future__ import annotations

import ipaddress

LOOPBACK_NAMES = frozenset({"localhost", "localhost.localdomain"})


def is_loopback(host: str) -> bool:
    """True when a server bound to ``host`` accepts connections from this machine only:
    ``localhost`` (any case), 127.0.0.0/8, ``::1`` (also bracketed, ``[::1]``) and IPv4-mapped
    loopback (``::ffff:127.0.0.1``). The wildcard (``""``, ``0.0.0.0``, ``::``) and every other
    name or address are not loopback."""
    name = host.strip().lower()
    if name in LOOPBACK_NAMES:
        return True
    try:
        address = ipaddress.ip_address(name.removeprefix("[").removesuffix("]"))
    except ValueError:
        return False
    mapped = getattr(address, "ipv4_mapped", None)  # only IPv6 addresses have it
    return bool(address.is_loopback or (mapped is not None and mapped.is_loopback))
