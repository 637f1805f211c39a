"""Client of the controller's admin endpoint (JSON lines on 127.0.0.1:50002)."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

from controller_target.admin import MUTATING
from controller_target.token import ENV_TOKEN, TokenError, default_token_path, read_token

from hil.addresses import is_loopback
from hil.errors import UserError

DEFAULT_ADMIN = ("127.0.0.1", 50002)


def find_token(address: tuple[str, int], token_file: str | os.PathLike | None = None) -> str:
    """The session token for the controller at ``address``: ``token_file`` if given, else
    ``$HIL_ADMIN_TOKEN``, else the file the controller wrote for that port."""
    if token_file is None and os.environ.get(ENV_TOKEN):
        return os.environ[ENV_TOKEN]
    if token_file is None and not is_loopback(address[0]):
        # the default file is this machine's session on that port: never send it elsewhere
        raise UserError(f"the controller at {address[0]}:{address[1]} is on another host: give "
                        f"its session's token with --token-file FILE or ${ENV_TOKEN}", exit_code=1)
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


class AdminConnection:
    """One JSON-lines connection to the admin endpoint, kept open for many requests (a
    poller such as ``hil dash``); errors are :class:`UserError` with what to do."""

    def __init__(self, address: tuple[str, int], timeout_s: float = 5.0) -> None:
        self.address, self.timeout_s = address, timeout_s
        self._sock: socket.socket | None = None
        self._buf = b""

    def __enter__(self) -> "AdminConnection":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
        self._sock, self._buf = None, b""

    def ask(self, req: dict) -> dict:
        """Send ``req`` (as given: no token is added here), return the reply object."""
        host, port = self.address
        try:
            if self._sock is None:
                self._sock = socket.create_connection((host, port), timeout=self.timeout_s)
            self._sock.sendall(json.dumps(req).encode() + b"\n")
            while b"\n" not in self._buf:
                chunk = self._sock.recv(65536)
                if not chunk:
                    break
                self._buf += chunk
        except ConnectionRefusedError:
            self.close()
            raise UserError(f"nothing listens on {host}:{port}: is the controller running? (hil "
                            "up starts one; its admin address is in its ready line)",
                            exit_code=1) from None
        except socket.timeout:
            self.close()
            raise UserError(f"the controller at {host}:{port} did not answer within "
                            f"{self.timeout_s:g} s", exit_code=1) from None
        except OSError as exc:
            self.close()
            raise UserError(f"cannot reach the controller at {host}:{port}: "
                            f"{exc.strerror or exc}", exit_code=1) from None
        line, sep, self._buf = self._buf.partition(b"\n")
        if not sep:
            self.close()
        try:
            reply = json.loads(line)
        except ValueError:
            self.close()
            raise UserError(f"the controller at {host}:{port} sent a reply that is not JSON: "
                            f"{line[:200]!r}", exit_code=1) from None
        if not isinstance(reply, dict):
            self.close()
            raise UserError(f"unexpected reply from {host}:{port}: {reply!r}", exit_code=1)
        return reply


def request(address: tuple[str, int], req: dict, timeout_s: float = 5.0,
            token_file: str | os.PathLike | None = None) -> dict:
    """Send one request on a new connection, return the reply (a dict with ``ok``). Requests
    that change the controller get the session token (see :func:`find_token`) unless they
    carry one."""
    if req.get("cmd") in MUTATING and "token" not in req:
        req = {**req, "token": find_token(address, token_file)}
    with AdminConnection(address, timeout_s) as conn:
        return conn.ask(req)
