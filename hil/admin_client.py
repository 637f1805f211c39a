"""Client of the controller's admin endpoint (JSON lines on 127.0.0.1:50002)."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

from controller_target.admin import MUTATING
from controller_target.token import ENV_TOKEN, TokenError, default_token_path, read_token

from .errors import UserError

DEFAULT_ADMIN = ("127.0.0.1", 50002)


def find_token(address: tuple[str, int], token_file: str | os.PathLike | None = None) -> str:
    """The session token for the controller at ``address``: ``token_file`` if given, else
    ``$HIL_ADMIN_TOKEN``, else the file the controller wrote for that port."""
    if token_file is None and os.environ.get(ENV_TOKEN):
        return os.environ[ENV_TOKEN]
    path = Path(token_file) if token_file is not None else default_token_path(address[1])
    try:
        return read_token(path)
    except TokenError as exc:
        raise UserError(f"{exc}", exit_code=1) from None


def parse_address(text: str, default_port: int) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = text, str(default_port)
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise UserError(f"address {text!r}: expected HOST:PORT, e.g. 127.0.0.1:{default_port}")
    return host or "127.0.0.1", int(port)


def request(address: tuple[str, int], req: dict, timeout_s: float = 5.0,
            token_file: str | os.PathLike | None = None) -> dict:
    """Send one request, return the reply (a dict with ``ok``). Requests that change the
    controller get the session token (see :func:`find_token`) unless they carry one."""
    host, port = address
    if req.get("cmd") in MUTATING and "token" not in req:
        req = {**req, "token": find_token(address, token_file)}
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as s:
            s.sendall(json.dumps(req).encode() + b"\n")
            buf = b""
            while not buf.endswith(b"\n"):
                chunk = s.recv(65536)
                if not chunk:
                    break
                buf += chunk
    except ConnectionRefusedError:
        raise UserError(f"nothing listens on {host}:{port}: is the controller running? (hil up "
                        "starts one; its admin address is in its ready line)", exit_code=1) from None
    except socket.timeout:
        raise UserError(f"the controller at {host}:{port} did not answer within {timeout_s:g} s",
                        exit_code=1) from None
    except OSError as exc:
        raise UserError(f"cannot reach the controller at {host}:{port}: {exc.strerror or exc}",
                        exit_code=1) from None
    try:
        reply = json.loads(buf)
    except ValueError:
        raise UserError(f"the controller at {host}:{port} sent a reply that is not JSON: "
                        f"{buf[:200]!r}", exit_code=1) from None
    if not isinstance(reply, dict):
        raise UserError(f"unexpected reply from {host}:{port}: {reply!r}", exit_code=1)
    return reply
