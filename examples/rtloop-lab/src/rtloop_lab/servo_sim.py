"""The smart servo's simulator, a process of its own: ``python -m rtloop_lab.servo_sim
[--port 0] [--period 0.005]``. It binds UDP on 127.0.0.1, prints one JSON line
``{"ready": true, "port": N}``, and answers each request of :mod:`rtloop_lab.servo_protocol`:
a command applies its torque to the mass-spring-damper of :mod:`rtloop_lab.model` for one
period (exact ZOH), a stop holds torque 0 and says so. A torque that is not finite is taken
as a stop. It runs until killed."""

from __future__ import annotations

import argparse
import json
import math
import socket
import sys

from rtloop_lab import servo_protocol as wire
from rtloop_lab.model import discrete


def serve(port: int, period: float, mass: float = 1.0, damping: float = 0.5,
          stiffness: float = 4.0) -> None:
    ad, bd = discrete(mass, damping, stiffness, 1.0, period)
    (a11, a12), (a21, a22) = ad.tolist()
    b1, b2 = float(bd[0, 0]), float(bd[1, 0])
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    print(json.dumps({"ready": True, "port": sock.getsockname()[1]}), flush=True)
    q = dq = t = 0.0
    stopped = True
    while True:
        datagram, peer = sock.recvfrom(64)
        parsed = wire.parse_request(datagram)
        if parsed is None:
            continue
        op, seq, torque = parsed
        if op == wire.STOP or (op == wire.COMMAND and not math.isfinite(torque)):
            stopped, torque = True, 0.0
        elif op == wire.COMMAND:
            stopped = False
        if op != wire.HELLO:
            u = 0.0 if stopped else torque
            q, dq = a11 * q + a12 * dq + b1 * u, a21 * q + a22 * dq + b2 * u
            t += period
        sock.sendto(wire.reply(op, seq, t, q, dq, wire.STOPPED if stopped else 0), peer)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m rtloop_lab.servo_sim")
    parser.add_argument("--port", type=int, default=0, help="UDP port on 127.0.0.1 (0: any)")
    parser.add_argument("--period", type=float, default=0.005, help="s a command lasts")
    args = parser.parse_args(argv)
    try:
        serve(args.port, args.period)
    except KeyboardInterrupt:
        return 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
