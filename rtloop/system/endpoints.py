"""Where each service of rtloop listens by default, and the name each one gives in its replies.

One place, so that no two services share a port by default, the command line's defaults and the
docs say the same, and a client that reaches the wrong service can say which one answered
("tcp://127.0.0.1:9874 is an rtloop emulator, not a run's control channel").

Every default binds loopback; each one is a key of the config (named beside it) or an option.
"""

from __future__ import annotations

from typing import Any

TELEMETRY = "tcp://127.0.0.1:9872"  # [telemetry] endpoint: rtloop run's PUB of every tick
CONTROL = "tcp://127.0.0.1:9873"  # [control] endpoint: rtloop status / get / set / stop
DAQ_EMULATOR = "tcp://127.0.0.1:9874"  # [emulator] endpoint: rtloop emulator's card
CAN_EMULATOR_HOST = "127.0.0.1"  # [driver.can] host: the socketcand server of the CAN drives
CAN_EMULATOR_PORT = 29536  # [driver.can] port: socketcand's own default
CAN_EMULATOR = f"tcp://{CAN_EMULATOR_HOST}:{CAN_EMULATOR_PORT}"
CAN_CHANNEL = "can0"  # [driver.can] channel

# The "service" of every reply of a request/reply socket, and what to call it in a message.
CONTROL_SERVICE = "rtloop-control"
EMULATOR_SERVICE = "rtloop-emulator"
SERVICES = {CONTROL_SERVICE: "a run's control channel", EMULATOR_SERVICE: "an rtloop emulator"}


class WrongService(Exception):
    """Another service than the one a client expects answered at its endpoint."""


def wrong_service(endpoint: str, reply: Any, expected: str) -> str | None:
    """None when ``reply`` (a decoded reply) names the ``expected`` service; else the one line
    that says what answered at ``endpoint`` instead."""
    service = reply.get("service") if isinstance(reply, dict) else None
    if service == expected:
        return None
    what = SERVICES.get(service, "") if isinstance(service, str) else ""
    return f"{endpoint} is {what or 'no rtloop service'}, not {SERVICES[expected]}"
