"""The proxy end to end on loopback: a plain-socket echo server behind it, plain-socket
clients in threads (``asyncio.to_thread``) while the test's loop runs the proxy."""

from __future__ import annotations

import asyncio
import socket
import struct
import threading
import time

import numpy as np
import pytest

from hil.faults.api import ControlClient
from hil.faults.models import swap_words
from hil.faults.proxy import FaultProxy, ProxyConfig
from hil.faults.spec import FaultSpec

from hil_tests.hil.faults.conftest import connect, recv_exactly, recv_until_closed

pytestmark = pytest.mark.timeout(20)


def echo_through(addr, blob: bytes, chunk: int = 65536) -> bytes:
    """Send ``blob`` (from a thread, so that neither side blocks) and read it back."""
    with connect(addr) as s:
        t = threading.Thread(target=lambda: [s.sendall(blob[i:i + chunk])
                                             for i in range(0, len(blob), chunk)])
        t.start()
        got = recv_exactly(s, len(blob))
        t.join(5)
        return got


def control(proxy: FaultProxy) -> ControlClient:
    return ControlClient(*proxy.control_address)


async def test_bytes_identical_with_no_fault(proxy):
    blob = np.random.default_rng(0).bytes(2_000_000)
    assert await asyncio.to_thread(echo_through, proxy.listen_address, blob) == blob
    await asyncio.sleep(0.05)
    st = proxy.stats()
    assert st["streams"]["upstream"]["bytes_in"] == st["streams"]["downstream"]["bytes_out"] == len(blob)
    assert st["connections"]["total"] == 1


async def test_slicer_down_to_one_byte_gives_identical_bytes(proxy):
    for stream in ("upstream", "downstream"):
        proxy.add_fault(FaultSpec("slicer", stream, {"size": 1}))
    blob = bytes(range(256)) * 8
    assert await asyncio.to_thread(echo_through, proxy.listen_address, blob, 100) == blob
    assert proxy.faults.get("slicer_downstream").counters["pieces"] == len(blob)


async def test_byte_swap_across_odd_writes(proxy):
    proxy.add_fault(FaultSpec("byte_swap", "upstream"))
    frame = struct.pack("<12f", *range(12))

    def run():
        with connect(proxy.listen_address) as s:
            for part in (frame[:5], frame[5:12], frame[12:]):
                s.sendall(part)
                time.sleep(0.01)
            return recv_exactly(s, 48)

    got = await asyncio.to_thread(run)
    assert got == swap_words(frame, 4) == struct.pack(">12f", *range(12))


async def test_reset_peer_gives_the_client_a_connection_reset(proxy, echo):
    proxy.add_fault(FaultSpec("reset_peer", attributes={"delay_ms": 100}))

    def run():
        with connect(proxy.listen_address) as s:
            s.sendall(b"ping")
            assert recv_exactly(s, 4) == b"ping"   # works until the reset
            with pytest.raises(ConnectionResetError):
                while s.recv(100):
                    pass

    await asyncio.to_thread(run)
    assert proxy.stats()["faults"]["reset_peer_downstream"] == {"resets": 1}
    assert proxy.stats()["closes"][-1]["rst"] is True


async def test_a_connection_reset_before_asyncio_hands_it_over_is_reset_when_it_arrives(proxy):
    """asyncio builds the protocol (our link) at accept and calls connection_made one loop
    turn later. A fault change in between pokes every link: a reset_peer fires on this one
    while it has no socket yet. The socket must then be reset when it arrives; it was left
    open and unserved (the client saw a silent connection: the flaky reset_peer row)."""
    loop = asyncio.get_running_loop()
    side = proxy._accept()  # what asyncio's accept does first: the protocol for the socket
    proxy.add_fault(FaultSpec("reset_peer", "downstream", name="rst"))  # pokes every link
    assert proxy.stats()["connections"]["open"] == 0  # the link is closed already
    with socket.create_server(("127.0.0.1", 0)) as listener:
        client = connect(listener.getsockname())
        accepted, _ = listener.accept()
    with client:
        await loop.connect_accepted_socket(lambda: side, accepted)  # connection_made now

        def read():
            client.settimeout(2.0)
            with pytest.raises(ConnectionResetError):  # not socket.timeout: silence
                client.recv(100)
        await asyncio.to_thread(read)
    assert proxy.stats()["connections"]["open"] == 0


async def test_blackhole_keeps_the_socket_open_but_silent_until_removed(proxy, echo):
    proxy.add_fault(FaultSpec("blackhole"))
    api = control(proxy)

    def run():
        with connect(proxy.listen_address) as s:
            s.sendall(b"into the void")
            s.settimeout(0.3)
            with pytest.raises(TimeoutError):
                s.recv(100)                     # silent, not closed
            api.remove("blackhole_downstream")
            s.settimeout(5)
            s.sendall(b"back")
            return recv_exactly(s, 4)

    assert await asyncio.to_thread(run) == b"back"
    assert proxy.stats()["faults"] == {}
    assert proxy.stats()["streams"]["upstream"]["bytes_out"] == len(b"into the void") + 4


async def test_limit_data_closes_after_n_bytes_on_every_connection(proxy, echo):
    proxy.add_fault(FaultSpec("limit_data", attributes={"bytes": 100}))

    def run():
        with connect(proxy.listen_address) as s:
            s.sendall(bytes(300))
            return recv_until_closed(s)

    for _ in range(3):  # a reconnecting controller: each connection has its own counter
        assert await asyncio.to_thread(run) == bytes(100)
    assert proxy.stats()["faults"]["limit_data_downstream"] == {"closes": 3}
    assert proxy.stats()["connections"]["total"] == 3


async def test_live_add_and_remove_change_an_open_connection(proxy):
    api = control(proxy)

    def run():
        with connect(proxy.listen_address) as s:
            def rtt():
                t0 = time.perf_counter()
                s.sendall(b"x" * 48)
                recv_exactly(s, 48)
                return time.perf_counter() - t0
            before = rtt()
            fault = api.add({"type": "latency", "stream": "downstream", "attributes": {"ms": 150}})
            during = rtt()
            api.update(fault["name"], attributes={"ms": 60})
            updated = rtt()
            api.remove(fault["name"])
            after = rtt()
            return before, during, updated, after

    before, during, updated, after = await asyncio.to_thread(run)
    assert before < 0.05 and after < 0.05
    assert 0.15 <= during < 0.5 and 0.06 <= updated < 0.14


async def test_stall_with_close_times_the_connection_out(proxy):
    proxy.add_fault(FaultSpec("stall", attributes={"ms": 150, "close": True}))

    def run():
        with connect(proxy.listen_address) as s:
            t0 = time.perf_counter()
            s.sendall(b"held")
            data = recv_until_closed(s)
            return data, time.perf_counter() - t0

    data, elapsed = await asyncio.to_thread(run)
    assert data == b"" and 0.13 <= elapsed < 1.0


async def test_client_close_closes_the_upstream_side(proxy, echo):
    def run():
        with connect(proxy.listen_address) as s:
            s.sendall(b"bye")
            recv_exactly(s, 3)

    await asyncio.to_thread(run)
    for _ in range(100):
        if echo.ends:
            break
        await asyncio.sleep(0.01)
    assert echo.ends == ["eof"]


async def test_server_close_reaches_the_client_after_slow_close():
    server = socket.create_server(("127.0.0.1", 0))
    server.settimeout(5)

    def serve():
        conn, _ = server.accept()
        conn.sendall(b"goodbye")
        conn.close()

    t = threading.Thread(target=serve)
    t.start()
    cfg = ProxyConfig(listen=("127.0.0.1", 0), upstream=server.getsockname(), control=None)
    async with FaultProxy(cfg) as proxy:
        proxy.add_fault(FaultSpec("slow_close", attributes={"delay_ms": 200}))

        def run():
            with connect(proxy.listen_address) as s:
                first = recv_exactly(s, 7)
                t0 = time.perf_counter()
                rest = recv_until_closed(s)
                return first, rest, time.perf_counter() - t0

        first, rest, elapsed = await asyncio.to_thread(run)
    t.join(5)
    server.close()
    assert (first, rest) == (b"goodbye", b"") and 0.15 <= elapsed < 1.0


async def test_unreachable_upstream_closes_the_client_with_a_reason(free_port):
    cfg = ProxyConfig(listen=("127.0.0.1", 0), upstream=("127.0.0.1", free_port), control=None)
    async with FaultProxy(cfg) as proxy:
        def run():
            with connect(proxy.listen_address) as s:
                return recv_until_closed(s)

        assert await asyncio.to_thread(run) == b""
        st = proxy.stats()
    assert st["connections"]["upstream_failures"] == 1
    assert f"cannot connect to upstream 127.0.0.1:{free_port}" in st["closes"][-1]["reason"]
    assert "Is the plant running there?" in st["closes"][-1]["reason"]


async def test_misbehaving_clients_do_not_hurt_the_next_one(proxy):
    def abusive():
        for _ in range(5):
            s = connect(proxy.listen_address)
            s.sendall(np.random.default_rng(1).bytes(10_000))
            s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            s.close()                            # RST with data in flight
        s = connect(proxy.listen_address)
        s.close()                                # connect and leave at once

    await asyncio.to_thread(abusive)
    assert await asyncio.to_thread(echo_through, proxy.listen_address, b"still fine") == b"still fine"
    for _ in range(100):
        if proxy.stats()["connections"]["open"] == 0:
            break
        await asyncio.sleep(0.01)
    assert proxy.stats()["connections"] == {"total": 7, "open": 0, "upstream_failures": 0}


async def test_corruption_is_the_same_for_the_same_seed(echo):
    blob = bytes(50_000)

    async def corrupted(seed):
        cfg = ProxyConfig(listen=("127.0.0.1", 0), upstream=echo.address, control=None, seed=seed)
        async with FaultProxy(cfg) as proxy:
            proxy.add_fault(FaultSpec("corrupt", "upstream", {"probability": 0.01}))
            return await asyncio.to_thread(echo_through, proxy.listen_address, blob, 777)

    a, b, c = await corrupted(1), await corrupted(1), await corrupted(2)
    assert a == b != c and a != blob


async def test_stop_closes_open_connections(echo):
    cfg = ProxyConfig(listen=("127.0.0.1", 0), upstream=echo.address, control=None)
    proxy = FaultProxy(cfg)
    await proxy.start()
    s = await asyncio.to_thread(connect, proxy.listen_address)
    await asyncio.to_thread(s.sendall, b"hi")
    assert await asyncio.to_thread(recv_exactly, s, 2) == b"hi"
    t0 = time.perf_counter()
    await proxy.stop()
    assert time.perf_counter() - t0 < cfg.shutdown_timeout_s
    assert await asyncio.to_thread(recv_until_closed, s) == b""
    s.close()


async def test_a_stall_holds_a_bounded_amount_then_lets_everything_through(echo):
    cfg = ProxyConfig(listen=("127.0.0.1", 0), upstream=echo.address, control=None,
                      max_held_bytes=100_000)
    async with FaultProxy(cfg) as proxy:
        proxy.add_fault(FaultSpec("stall", "upstream"))
        blob = np.random.default_rng(2).bytes(3_000_000)
        job = asyncio.ensure_future(asyncio.to_thread(echo_through, proxy.listen_address, blob))
        peak = 0
        for _ in range(30):
            await asyncio.sleep(0.01)
            peak = max(peak, proxy.stats()["streams"]["upstream"]["held_bytes"])
        assert 0 < peak <= 100_000 + 256 * 1024       # reading paused at the cap (+ one read)
        assert not job.done()
        proxy.remove_fault("stall_upstream")
        assert await asyncio.wait_for(job, 10) == blob
