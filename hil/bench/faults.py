"""What the proxy costs with no fault: added round-trip latency and throughput.

``python -m hil.bench.faults`` (or :func:`run_proxy_bench`): an echo server (a child
process, blocking sockets, TCP_NODELAY) is reached directly and through ``hil proxy`` (a
child process, as in a session), in alternating blocks of round trips in the same run, so
that both see the same machine. One round trip = send one frame, read it back. Then
bulk throughput: 64 KiB writes echoed back for ``throughput_s``, each byte crossing the
proxy once each way.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import socket
import sys
import threading
import time

from hil_timing.clock import RealClock, reduce_timer_slack
from hil_timing.stats import LatencyStats

from hil.runners.launcher import Child, address_of
from hil.faults.process import READY_TIMEOUT_S, ProxyProcess

TARGET_ADDED_P99_US = 100.0
IO_TIMEOUT_S = 10.0
clock = RealClock()


def serve_echo() -> int:
    """``--echo``: echo every byte back, a thread per connection, on 127.0.0.1 and a port
    from the OS, until killed; prints ``echo ready: HOST:PORT``."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(8)
    print("echo ready: %s:%d " % sock.getsockname(), flush=True)

    def echo(conn: socket.socket) -> None:
        try:
            while data := conn.recv(1 << 16):
                conn.sendall(data)
        except OSError:
            pass
        finally:
            conn.close()

    while True:
        conn, _ = sock.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        threading.Thread(target=echo, args=(conn,), daemon=True).start()


def _connect(addr) -> socket.socket:
    s = socket.create_connection(tuple(addr), timeout=IO_TIMEOUT_S)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return s


def _recv_exactly(s: socket.socket, n: int) -> None:
    got = 0
    while got < n:
        chunk = s.recv(n - got)
        if not chunk:
            raise ConnectionError(f"the echo path closed after {got} of {n} bytes")
        got += len(chunk)


def _round_trips(s: socket.socket, msg: bytes, count: int, stats: LatencyStats | None,
                 period_s: float = 0.0) -> None:
    """``count`` round trips, back to back, or one every ``period_s`` (as a control loop)."""
    perf = time.perf_counter
    n = len(msg)
    start = perf()
    for k in range(count):
        if period_s:
            clock.sleep_until(start + k * period_s)
        t0 = perf()
        s.sendall(msg)
        _recv_exactly(s, n)
        if stats is not None:
            stats.add(perf() - t0)


def _throughput(addr, seconds: float, chunk_bytes: int) -> float:
    """Bytes per second echoed back through ``addr`` with ``chunk_bytes`` writes."""
    s = _connect(addr)
    chunk = bytes(chunk_bytes)
    stop = threading.Event()
    sent = [0]

    def sender() -> None:
        try:
            while not stop.is_set():
                s.sendall(chunk)
                sent[0] += len(chunk)
        except OSError:
            pass

    t = threading.Thread(target=sender, daemon=True)
    got = 0
    t0 = time.perf_counter()
    t.start()
    while time.perf_counter() - t0 < seconds:
        data = s.recv(1 << 18)
        if not data:
            break
        got += len(data)
    elapsed = time.perf_counter() - t0
    stop.set()
    s.shutdown(socket.SHUT_WR)
    try:
        while s.recv(1 << 18):
            pass
    except OSError:
        pass
    t.join(IO_TIMEOUT_S)
    s.close()
    return got / elapsed


def run_proxy_bench(*, round_trips: int = 20_000, frame_bytes: int = 48, block: int = 500,
                    warmup: int = 500, period_s: float = 0.0, throughput_s: float = 1.0,
                    chunk_bytes: int = 1 << 16) -> dict:
    """Round trips of ``frame_bytes`` directly and through a ``hil proxy`` child with no
    fault (alternating blocks of ``block``; back to back, or one every ``period_s`` as a
    control loop sends), then bulk throughput both ways. Returns the percentiles in
    microseconds and what the proxy adds (p50, p99 of proxy minus direct)."""
    reduce_timer_slack()
    echo = Child("echo", "hil.bench.faults", ["--echo"])
    msg = bytes(i % 256 for i in range(frame_bytes))
    try:
        echo_address = address_of(echo.wait_ready(READY_TIMEOUT_S))
        with ProxyProcess(upstream=echo_address, extra_args=("--log-level", "warning")) as proxy:
            direct, via = _connect(echo_address), _connect(proxy.listen)
            for s in (direct, via):
                _round_trips(s, msg, warmup, None)
            d_stats, p_stats = LatencyStats(), LatencyStats()
            done = 0
            while done < round_trips:
                k = min(block, round_trips - done)
                _round_trips(direct, msg, k, d_stats, period_s)
                _round_trips(via, msg, k, p_stats, period_s)
                done += k
            direct.close()
            via.close()
            tp_direct = _throughput(echo_address, throughput_s, chunk_bytes) if throughput_s else None
            tp_proxy = _throughput(proxy.listen, throughput_s, chunk_bytes) if throughput_s else None
            proxy_stats = proxy.stats()
    finally:
        echo.kill()
    d, p = d_stats.summary_us(), p_stats.summary_us()
    added = {"p50": round(p["p50"] - d["p50"], 2), "p99": round(p["p99"] - d["p99"], 2)}
    return {
        "date": datetime.date.today().isoformat(),
        "machine": f"{platform.machine()} {os.cpu_count()} CPUs, Python {platform.python_version()}",
        "cpus": sorted(os.sched_getaffinity(0)),
        "frame_bytes": frame_bytes, "round_trips": round_trips, "period_s": period_s,
        "direct_us": d, "proxy_us": p, "added_us": added,
        "target_added_p99_us": TARGET_ADDED_P99_US,
        "meets_target": added["p99"] <= TARGET_ADDED_P99_US,
        "throughput_bytes_per_s": {"direct": tp_direct, "proxy": tp_proxy,
                                   "chunk_bytes": chunk_bytes},
        "proxy_bytes": {s: proxy_stats["streams"][s]["bytes_in"] for s in proxy_stats["streams"]},
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil.bench.faults", description=__doc__)
    ap.add_argument("--round-trips", type=int, default=20_000)
    ap.add_argument("--frame-bytes", type=int, default=48)
    ap.add_argument("--period", type=float, default=0.0, metavar="S",
                    help="one round trip every S seconds (default 0: back to back)")
    ap.add_argument("--throughput-s", type=float, default=1.0)
    ap.add_argument("--json", action="store_true", help="print the result as JSON only")
    ap.add_argument("--echo", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.echo:
        return serve_echo()
    r = run_proxy_bench(round_trips=args.round_trips, frame_bytes=args.frame_bytes,
                        period_s=args.period, throughput_s=args.throughput_s)
    if args.json:
        print(json.dumps(r, indent=1))
        return 0
    d, p, a = r["direct_us"], r["proxy_us"], r["added_us"]
    tp = r["throughput_bytes_per_s"]
    pace = f"one every {r['period_s'] * 1e3:g} ms" if r["period_s"] else "back to back"
    pinned = f", pinned to CPU {r['cpus']}" if len(r["cpus"]) < os.cpu_count() else ""
    print(f"{r['date']} {r['machine']}{pinned}: {r['round_trips']} round trips of "
          f"{r['frame_bytes']} B, {pace}")
    print(f"  direct   p50 {d['p50']:8.1f} us  p99 {d['p99']:8.1f} us  max {d['max']:8.1f} us")
    print(f"  proxy    p50 {p['p50']:8.1f} us  p99 {p['p99']:8.1f} us  max {p['max']:8.1f} us")
    print(f"  added    p50 {a['p50']:8.1f} us  p99 {a['p99']:8.1f} us  (target p99 <= "
          f"{r['target_added_p99_us']:g} us: {'met' if r['meets_target'] else 'NOT met'})")
    if tp["proxy"] is not None:
        print(f"  throughput (64 KiB writes, echoed): direct {tp['direct'] / 1e6:.0f} MB/s, "
              f"proxy {tp['proxy'] / 1e6:.0f} MB/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
