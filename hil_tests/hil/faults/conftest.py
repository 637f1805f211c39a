"""Shared helpers of the fault tests: a plain-socket echo server on a port from the OS, and
an in-process proxy in front of it (the test's loop runs the proxy; blocking client calls
go through ``asyncio.to_thread`` so that the loop keeps serving)."""

from __future__ import annotations

import socket
import threading

import pytest

from hil.faults.proxy import FaultProxy, ProxyConfig

IO_TIMEOUT_S = 5.0


class EchoServer:
    """Echo every byte back; records how each connection ended (``ends``)."""

    def __init__(self) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(8)
        self.sock.settimeout(0.05)
        self.address = self.sock.getsockname()
        self.ends: list[str] = []
        self.accepted = 0
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._accept, daemon=True)]
        self._threads[0].start()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            self.accepted += 1
            conn.settimeout(IO_TIMEOUT_S)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            t = threading.Thread(target=self._echo, args=(conn,), daemon=True)
            self._threads.append(t)
            t.start()

    def _echo(self, conn: socket.socket) -> None:
        with conn:
            try:
                while data := conn.recv(65536):
                    conn.sendall(data)
                self.ends.append("eof")
            except ConnectionResetError:
                self.ends.append("reset")
            except OSError as exc:
                self.ends.append(f"error {exc}")

    def close(self) -> None:
        self._stop.set()
        self.sock.close()
        for t in self._threads:
            t.join(IO_TIMEOUT_S)


def connect(addr, timeout: float = IO_TIMEOUT_S) -> socket.socket:
    s = socket.create_connection(tuple(addr), timeout=timeout)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return s


def recv_exactly(s: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = s.recv(n - len(buf))
        if not chunk:
            raise EOFError(f"closed after {len(buf)} of {n} bytes")
        buf += chunk
    return bytes(buf)


def recv_until_closed(s: socket.socket) -> bytes:
    buf = bytearray()
    while chunk := s.recv(65536):
        buf += chunk
    return bytes(buf)


@pytest.fixture
def echo():
    server = EchoServer()
    yield server
    server.close()


@pytest.fixture
async def proxy(echo):
    """A proxy on 127.0.0.1:0 in front of the echo server, control API on port 0."""
    p = FaultProxy(ProxyConfig(listen=("127.0.0.1", 0), upstream=echo.address,
                               control=("127.0.0.1", 0)))
    await p.start()
    yield p
    await p.stop()
