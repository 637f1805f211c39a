"""``HOST:PORT`` flags of the fault proxy's verbs (``hil proxy``, ``hil fault``), and the
warning for listening off loopback (the proxy process and its verbs share them)."""

from __future__ import annotations


from hil.addresses import is_loopback
from hil.errors import UserError

DEFAULT_LISTEN = "127.0.0.1:50011"
DEFAULT_UPSTREAM = "127.0.0.1:50001"
DEFAULT_CONTROL = "127.0.0.1:8474"


def parse_address(text: str, flag: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:PORT`` for IPv6; a bare ``PORT`` means 127.0.0.1)."""
    text = text.strip()
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = "127.0.0.1", text
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    try:
        number = int(port)
    except ValueError:
        number = -1
    if not host or not 0 <= number <= 65535:
        raise UserError(f"{flag} {text!r} is not an address: expected HOST:PORT such as "
                        "127.0.0.1:50011 (port 0 = any free port)")
    return host, number


def format_address(addr: tuple[str, int]) -> str:
    host, port = addr[0], addr[1]
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def exposure_warning(what: str, host: str) -> str | None:
    """The warning for listening on a non-loopback address, or None."""
    if is_loopback(host):
        return None
    return (f"{what} listens on {host}: other machines can reach it "
            f"{'and drive the plant through it' if what == 'data' else 'and change the faults'}"
            "; use 127.0.0.1 unless you need this")
