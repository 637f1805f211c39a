"""Is a host the loopback interface? The one rule every workbench client and server of the
``hil`` CLI uses (the admin client's token, the tuning page's Host check, the fault proxy's
exposure warning, ``hil dash``'s bind warning)."""

from __future__ import annotations

import ipaddress


def is_loopback(host: str) -> bool:
    """``localhost`` (with or without the root dot), ``::1`` (bracketed or not) or an IPv4
    address in 127.0.0.0/8; not a name that merely starts with "127.", such as
    127.0.0.1.attacker.example (DNS rebinding)."""
    host = host.strip().lower()
    if host in ("localhost", "localhost."):
        return True
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
