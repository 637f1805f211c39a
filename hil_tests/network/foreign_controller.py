"""A controller that is not ours: a plain-socket script (as a user's Simulink model would be)
that answers each 48-byte state frame with a 24-byte PWM command and reconnects when dropped.
It holds the pose it first sees with a proportional duty around a rough gravity guess.

    python foreign_controller.py HOST PORT
"""

import socket
import struct
import sys
import time

HOST, PORT = sys.argv[1], int(sys.argv[2])
HOLD = (0.0, 0.2468, 0.0981, 0.0, 0.0014, 0.0)  # about g(qs) / peak torque
KP_DUTY_PER_RAD = 2.0


def session():
    s = socket.create_connection((HOST, PORT), timeout=5)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    buf = b""
    q_hold = None
    while True:
        chunk = s.recv(4096)
        if not chunk:
            return
        buf += chunk
        while len(buf) >= 48:
            q = struct.unpack("<6f", buf[:24])
            buf = buf[48:]
            if q_hold is None:
                q_hold = q
            duty = [max(-1.0, min(1.0, h + KP_DUTY_PER_RAD * (r - x)))
                    for h, r, x in zip(HOLD, q_hold, q)]
            s.sendall(struct.pack("<6f", *duty))


while True:
    try:
        session()
    except OSError:
        pass
    time.sleep(0.1)
