"""The minimal loop ``hil bench`` compares the full system with (same run, same machine).

Two processes, blocking sockets, the PUMA560's frame sizes (48-byte state, 24-byte
command), a trivial plant step (``q += T qd; qd += T duty``) and a trivial controller
(``duty = -0.1 q``): what a hand-written Python HIL loop costs, nothing else.

    python -m hil.bench.baseline plant PORTFILE      # serves one client, lockstep
    python -m hil.bench.baseline controller PORT STEPS   # prints steps/s as JSON
"""

from __future__ import annotations

import json
import socket
import struct
import sys
import time

N = 6
STATE = struct.Struct(f"<{2 * N}f")
COMMAND = struct.Struct(f"<{N}f")
T = 0.001


def _read_exact(sock: socket.socket, buf: bytearray) -> bool:
    view = memoryview(buf)
    got = 0
    while got < len(buf):
        n = sock.recv_into(view[got:])
        if not n:
            return False
        got += n
    return True


def plant(port_file: str) -> None:
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    with open(port_file, "w") as f:
        f.write(str(srv.getsockname()[1]))
    conn, _ = srv.accept()
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    q = [0.1] * N
    qd = [0.0] * N
    cmd = bytearray(COMMAND.size)
    conn.sendall(STATE.pack(*q, *qd))
    try:
        while _read_exact(conn, cmd):
            duty = COMMAND.unpack(cmd)
            for i in range(N):
                q[i] += T * qd[i]
                qd[i] += T * duty[i]
            conn.sendall(STATE.pack(*q, *qd))
    except (ConnectionResetError, BrokenPipeError):
        pass  # the client is done
    conn.close()


def controller(port: int, steps: int) -> dict:
    sock = socket.create_connection(("127.0.0.1", port))
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    state = bytearray(STATE.size)
    t0 = time.perf_counter()
    for _ in range(steps):
        if not _read_exact(sock, state):
            break
        q = STATE.unpack(state)[:N]
        sock.sendall(COMMAND.pack(*[-0.1 * x for x in q]))
    wall = time.perf_counter() - t0
    sock.close()
    return {"steps": steps, "wall_s": wall, "steps_per_s": steps / wall}


if __name__ == "__main__":
    if sys.argv[1] == "plant":
        plant(sys.argv[2])
    else:
        print(json.dumps(controller(int(sys.argv[2]), int(sys.argv[3]))))
