"""Driver kind ``lab_servo``: the smart servo of :mod:`rtloop_lab.servo_sim` over UDP
(:mod:`rtloop_lab.servo_protocol`). Its device brings its own physics and reports SI positions
and velocities (``needs_plant = False``, ``reports_si = True``): no ``[plant]`` or ``[rig]``.

Each ``write`` sends the command with the next sequence number and waits at most ``timeout``
for the reply that echoes it (a stale, corrupt or foreign datagram is dropped), ``retries``
more times, then raises :class:`rtloop.errors.DriverError`. ``safe_stop`` sends stops until
the servo confirms one (its status says stopped) or the attempts run out, and says which.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from drivers.base import Driver, Sample
from rtloop.errors import ConfigError, DriverError
from rtloop_lab import servo_protocol as wire

try:  # the declared-settings helper, where rtloop exports it
    from rtloop import setting
except ImportError:  # pragma: no cover - an rtloop without the plugin API
    from rtloop.settings.declare import setting


@dataclass(frozen=True)
class ServoParams:
    """``[driver.lab_servo]``: where the servo listens, and how long to wait for it."""

    host: str = setting("127.0.0.1", "the servo's address")
    port: int = setting(9990, "its UDP port", ge=1, le=65535)
    timeout: float = setting(0.05, "s per attempt", gt=0.0, le=10.0)
    retries: int = setting(2, "attempts after the first", ge=0, le=100)


class SmartServo(Driver):
    """One joint on the UDP smart servo; see the module docstring."""

    kind = "lab_servo"
    keys = ServoParams
    reports_si = True
    needs_plant = False

    def __init__(self, params: ServoParams, config: Any) -> None:
        if config is not None and len(config.joints) != 1:
            raise ConfigError(config.file, "joints", f"the smart servo drives one joint, the "
                                                     f"config names {len(config.joints)}")
        self.params = params
        self.seq = 0
        self.sock: socket.socket | None = None
        self.sample = Sample(0.0, [0.0], [0.0])
        self.dropped = 0

    def open(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.connect((self.params.host, self.params.port))
        self._exchange(wire.HELLO, 0.0)

    def _exchange(self, op: int, torque: float) -> int:
        """Send ``op`` and return the reply's status, after updating the sample."""
        if self.sock is None:
            raise DriverError("the servo's link is not open")
        p = self.params
        for _ in range(p.retries + 1):
            self.seq = (self.seq + 1) & 0xFFFFFFFF
            try:
                self.sock.send(wire.request(op, self.seq, torque))
            except OSError as e:
                raise DriverError(f"the servo at {p.host}:{p.port}: {e}") from None
            deadline = time.monotonic() + p.timeout
            while (left := deadline - time.monotonic()) > 0:
                self.sock.settimeout(left)
                try:
                    datagram = self.sock.recv(64)
                except TimeoutError:
                    break
                except OSError:  # ICMP port unreachable: nobody there (yet)
                    break
                parsed = wire.parse_reply(datagram)
                if parsed is None or parsed[1] != self.seq or parsed[0] != op:
                    self.dropped += 1
                    continue
                _, _, t, q, dq, status = parsed
                self.sample = Sample(t, [q], [dq])
                return status
        raise DriverError(f"the servo at {p.host}:{p.port} did not answer within "
                          f"{p.timeout:g} s, {p.retries + 1} times")

    def read(self) -> Sample:
        return self.sample

    def write(self, voltages: Sequence[float]) -> None:
        self._exchange(wire.COMMAND, float(voltages[0]))

    def safe_stop(self) -> str | None:
        if self.sock is None:
            return None
        try:
            status = self._exchange(wire.STOP, 0.0)
        except DriverError as e:
            return f"the servo's stop was not confirmed: {e}"
        if status & wire.STOPPED:
            return "the servo confirmed its stop (torque 0 held)"
        return "the servo answered the stop without confirming it"

    def counters(self) -> dict[str, int]:
        return {"dropped": self.dropped}

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None
