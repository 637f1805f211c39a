#!/usr/bin/env python3
"""Healthchecks of the app image's services in docker-compose.yml (installed in the image as
/usr/local/bin/hil-healthcheck; runs on the image's venv Python).

    hil-healthcheck listening PORT    a socket listens on PORT (read from /proc/net/tcp*:
                                      no connection is made, so the plant never sees a
                                      would-be controller connect and leave)
    hil-healthcheck admin HOST:PORT   the controller's admin endpoint answers
                                      {"cmd": "status"} (read-only, needs no token)

Exit 0 when healthy, 1 with one line on stderr otherwise.
"""

from __future__ import annotations

import sys

LISTEN = "0A"  # TCP state code of a listening socket in /proc/net/tcp


def listening(port: int, tables=("/proc/net/tcp", "/proc/net/tcp6")) -> bool:
    for table in tables:
        try:
            with open(table, encoding="ascii") as f:
                rows = f.read().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            fields = row.split()
            local, state = fields[1], fields[3]
            if state == LISTEN and int(local.rsplit(":", 1)[1], 16) == port:
                return True
    return False


def check(argv: list[str]) -> str:
    """Raise (with the reason) unless healthy; return what was seen."""
    what, arg = argv
    if what == "listening":
        if not listening(int(arg)):
            raise RuntimeError(f"nothing listens on port {arg}")
        return f"port {arg} is listening"
    if what == "admin":
        from hil.admin_client import parse_address, request
        reply = request(parse_address(arg, 50002), {"cmd": "status"}, timeout_s=2.0)
        if not reply.get("ok"):
            raise RuntimeError(f"admin {arg} answered {reply}")
        return f"controller {reply.get('state')}"
    raise ValueError(f"unknown check {what!r}: expected listening or admin")


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    try:
        print(check(argv))
    except Exception as exc:  # noqa: BLE001 - any failure is "unhealthy", in one line
        print(f"unhealthy: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
