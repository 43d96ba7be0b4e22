"""What the bus drivers share: ``can`` (VESC), ``canopen`` (CiA 402) and ``odrive`` (ODrive)
each talk to drives on a python-can bus, and each keeps its protocol in its own module; the
plumbing around that protocol is here, once.

- :func:`read_bus_keys`: the ``interface``, ``host`` and ``spawn_emulator`` of a bus driver's
  table, read first (``spawn_emulator`` only counts for a socketcand bus on this machine).
- :func:`take_id`: no two joints' drives with one id.
- :func:`open_bus`: the bus opened from :class:`drivers.base.CanBusKeys` (a socketcand server
  asked once for a connection first), and its name for messages (:meth:`CanBusKeys.where`).
- :class:`BusDriver`: the base of the three: one table per joint, ``steppable`` from the
  params, the sample's time, the spawned server stopped at close.
- :class:`FrameBusDriver`: a driver that sends and receives python-can frames itself (the VESC
  and ODrive drivers; the CiA 402 driver leaves that to ``canopen``): a failing send or
  receive is a :class:`rtloop.errors.DriverError` naming the bus.
"""

from __future__ import annotations

import logging
import socket
import time
from collections.abc import Callable
from typing import Any, TypeVar

import can

from drivers.base import LOOPBACK, CanBusKeys, Driver, SpawnsDriveServer
from rtloop.errors import ConfigError, DriverError
from rtloop.settings.declare import Section, read_setting

T = TypeVar("T")


def one_line(exc: BaseException) -> str:
    """A python-can error as one line: python-can's socketcand client puts the whole traceback
    into some of its messages (``Failed to receive: ... Traceback (most recent call last):``)."""
    text = str(exc).split("Traceback (most recent call last)")[0]
    return " ".join(text.split()) or type(exc).__name__


def read_bus_keys(keys: type, s: Section) -> dict[str, Any]:
    """``interface``, ``host`` and ``spawn_emulator`` of ``s`` (``keys``: its dataclass), to
    pass on to ``read_settings``. python-can's interfaces are checked here, not listed in the
    key reference (they change with its version); only a socketcand bus on this machine can be
    the emulator's (a real bus has real drives), so elsewhere ``spawn_emulator`` is False."""
    interface = read_setting(keys, s, "interface", choices=sorted(can.VALID_INTERFACES))
    host = read_setting(keys, s, "host")
    spawn = (read_setting(keys, s, "spawn_emulator") and interface == "socketcand"
             and host in LOOPBACK)
    return {"interface": interface, "host": host, "spawn_emulator": spawn}


def take_id(j: Section, key: str, value: int, ids: set[int]) -> None:
    """Add ``value``, the drive id of joint table ``j`` (its key ``key``: a node or controller
    id), to ``ids``, those of the tables before it; a config error if one of them has it."""
    if value in ids:
        raise j.error(key, f"{value} is used by another joint")
    ids.add(value)


def open_bus(p: CanBusKeys, port: int, timeout: float, connect: Callable[..., T],
             tcp_tune: bool = True) -> tuple[T, str]:
    """``connect(interface=, channel=, ...)`` (``can.Bus``, or a ``canopen.Network``'s
    ``connect``) with the keys of ``p`` and ``port`` (the socketcand server's: a spawned one's
    is not the config's); returns what it returns and the bus's name for messages. A
    socketcand server is asked once for a connection first (within ``timeout``). Whatever
    fails is a DriverError naming the bus."""
    kwargs: dict[str, Any] = {"interface": p.interface, "channel": p.channel}
    if p.bitrate is not None:
        kwargs["bitrate"] = p.bitrate
    where = p.where(port)
    if p.interface == "socketcand":
        kwargs.update(host=p.host, port=port, tcp_tune=tcp_tune)  # no Nagle, quick ACKs
        # A TCP read that ends mid-frame is normal; the stock client warns of each one, and
        # logs each failure with its traceback before raising it: the DriverError says it,
        # once, in one line (one_line).
        logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.CRITICAL)
        # The stock client retries a refused connect for 10 s, logging each try: ask once.
        try:
            socket.create_connection((p.host, port), timeout=timeout).close()
        except OSError as exc:
            raise DriverError(f"cannot reach the socketcand server at {p.host}:{port}: "
                              f"{exc.strerror or exc}") from None
    try:
        return connect(**kwargs), where
    except Exception as exc:  # noqa: BLE001 - every interface fails its own way
        raise DriverError(f"cannot open the CAN bus ({where}): {one_line(exc)}") from None


class BusDriver(SpawnsDriveServer, Driver):
    """The base of a driver of drives on a CAN bus: its params are a
    :class:`drivers.base.CanBusKeys` with ``joints`` (a table per joint) and
    ``spawn_emulator``; the driver sets ``where`` (the bus, for messages) at open."""

    names: list[str]
    ticks: int
    period: float
    lockstep: bool
    _opened_at: float
    where: str = ""

    @classmethod
    def joint_names(cls, params: Any, config: Any) -> list[str]:
        """The config's joints, in order; ConfigError unless ``[driver.<kind>.joints]`` has
        one table for each of them and no other."""
        names = [j.name for j in config.joints]
        if sorted(params.joints) != sorted(names):
            raise ConfigError(config.file, f"driver.{cls.kind}.joints",
                              f"needs one table per joint ({', '.join(names)}), "
                              f"got {', '.join(params.joints) or 'none'}")
        return names

    # Driver.steppable is a class attribute; here it depends on the bus the config names.
    @property
    def steppable(self) -> bool:  # type: ignore[override]
        """:attr:`drivers.base.CanBusKeys.steppable`: the emulated drives' paths only."""
        return bool(self.params.steppable)

    def sample_time(self) -> float:
        """The time of this tick's sample: lockstep's virtual time, else the wall time since
        open."""
        return self.ticks * self.period if self.lockstep else time.monotonic() - self._opened_at

    def stop_server(self) -> None:
        """Stop the spawned emulated drives' server, if any (the end of ``close``)."""
        if self.server is not None:
            self.server.stop()
            self.server = None


class FrameBusDriver(BusDriver):
    """A bus driver that sends and receives the python-can frames itself (``bus``); its
    ``_handle`` takes each frame received, its ``stats`` count ``frames_out``."""

    bus: can.BusABC | None
    stats: dict[str, int]

    def _handle(self, msg: can.Message) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def _open_bus(self, port: int, timeout: float, tcp_tune: bool = True) -> str:
        """``can.Bus`` from the config (:func:`open_bus`); returns where it is, for messages."""
        self.bus, self.where = open_bus(self.params, port, timeout, can.Bus, tcp_tune)
        return self.where

    def _put(self, msg: can.Message) -> None:
        """Send ``msg``; a failure is a DriverError naming the bus."""
        if self.bus is None:
            raise DriverError("the CAN bus is not open")
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            raise DriverError(f"CAN send failed ({self.where}): {one_line(exc)}") from None
        self.stats["frames_out"] += 1

    def _recv(self, timeout: float) -> can.Message | None:
        """The next frame within ``timeout`` (s), or None; a failure is a DriverError."""
        if self.bus is None:
            raise DriverError("the CAN bus is not open")
        try:
            return self.bus.recv(timeout)
        except (can.CanError, OSError) as exc:
            raise DriverError(f"CAN receive failed ({self.where}): {one_line(exc)}") from None

    def _drain(self) -> None:
        """Handle every frame already received, without waiting."""
        msg = self._recv(0.0)
        while msg is not None:
            self._handle(msg)
            msg = self._recv(0.0)

    def _end_link(self) -> None:
        """What the link needs before the bus's shutdown (nothing by default)."""

    def close(self) -> None:
        if self.bus is not None:
            try:
                self._end_link()
                self.bus.shutdown()
            except Exception:  # noqa: BLE001 - closing a dead link must not hide the reason
                pass
            self.bus = None
        self.stop_server()
