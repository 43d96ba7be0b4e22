"""The ``canopen`` driver: joints on CiA 402 servo drives (Maxon EPOS4, Elmo, Copley, Nanotec,
...) over a CAN bus, through the ``canopen`` package and python-can.

The bus is ``canopen.Network().connect(interface, channel, ...)`` from ``[driver.canopen]``:
``socketcand`` (with ``host``/``port``: the emulated drives of :mod:`emulator.drive_server`, or
a real socketcand), ``socketcan`` (``channel = "can0"``), ``pcan``, ``kvaser`` or any other
python-can interface. Per joint (``[driver.canopen.joints.<joint>]``) a drive: its node id, the
EDS or DCF file of its object dictionary (by default the shipped ``rtloop/wire/cia402.eds``),
its mode of operation: cyclic synchronous torque, velocity or position (10, 9, 8), which must be
the joint's actuator command (torque, velocity, position; checked at load), and the
following-error window of CSP (rad at the joint; the drive's own check, 0x6065/0x6066).

- open: for each drive the sequence of :func:`rtloop.wire.cia402.open_drive`: NMT reset node
  and its boot-up, pre-operational, the device type and supported modes, the unit factors read
  by SDO (0x608F, 0x6091, 0x6076, 0x60A9: never assumed), the mode, the cycle, the heartbeat
  producer time, the PDO mapping (RPDO1 controlword + target; TPDO1 statusword + position;
  TPDO2 velocity + torque; synchronous), NMT operational, the state machine to Operation
  Enabled, each step confirmed by the statusword; then one cycle holding the joint, which
  proves the PDOs. The joint's zero is its position at open (as the ``can`` driver's).
- each tick: ``read`` takes each drive's TPDOs of the last SYNC (lockstep: within
  ``lockstep_timeout_ms`` of wall time; realtime: ``tpdo_timeout_ms``); ``write`` puts each
  drive's RPDO1 (controlword Enable Operation and the target in the drive's units) and one
  SYNC on the bus. In lockstep the emulated drives step one period per SYNC
  (:mod:`emulator.cia402_drive`); a real bus cannot be stepped (refused at load).
- An EMCY with an error code, the statusword's fault bit (the drive's 0x603F), a heartbeat
  older than ``heartbeat_timeout_ms`` or not operational, or a missing TPDO: DriverError (exit
  3) naming the joint, the node, the drive's error code and its text.
- safe stop: quick stop (the drive brakes on its quick-stop ramp), then disable voltage, once a
  SYNC per period until every statusword shows Switch On Disabled (or Fault) or for
  ``stop_timeout_ms``; one line says which. Never raises.

With ``spawn_emulator = true`` and a socketcand bus on a loopback host, open starts
``python -m emulator.drive_server CONFIG --kind cia402`` as a child and close stops it; on any
other bus the key does nothing (the docs' CiA 402 how-to).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import can
import canopen

from drivers.base import CanBusKeys, Sample
from drivers.bus import BusDriver, one_line, open_bus, read_bus_keys, take_id
from rtloop.errors import DriverError
from rtloop.settings.declare import Section, read_settings, setting
from rtloop.system.launch import EmulatorProcess
from rtloop.wire import cia402 as co

# mode of operation -> the command interface it takes
MODE_INTERFACES = {co.CYCLIC_SYNCHRONOUS_TORQUE: "torque",
                   co.CYCLIC_SYNCHRONOUS_VELOCITY: "velocity",
                   co.CYCLIC_SYNCHRONOUS_POSITION: "position"}


def shipped_eds() -> str:
    """The path of the shipped CiA 402 EDS (``rtloop/wire/cia402.eds``)."""
    return str(resources.files("rtloop.wire").joinpath("cia402.eds"))


@dataclass(frozen=True)
class JointNode:
    """``[driver.canopen.joints.<joint>]``: the drive of one joint."""

    node_id: int = setting(1, "the drive's CANopen node id", ge=1, le=127)
    eds: str | None = setting(None, "the drive's EDS or DCF file (relative to the config; "
                                    "unset: the shipped rtloop/wire/cia402.eds)")
    mode: int = setting(co.CYCLIC_SYNCHRONOUS_VELOCITY, "mode of operation: 10 cyclic "
                                                        "synchronous torque, 9 velocity, 8 "
                                                        "position (the actuator's command)",
                        ge=8, le=10)
    following_error_window: float | None = setting(None, "rad at the joint: CSP's following-"
                                                         "error window (0x6065; unset: the "
                                                         "drive's)", gt=0.0, le=100.0)
    following_error_timeout_ms: int | None = setting(None, "ms beyond the window before the "
                                                           "fault (0x6066; unset: the drive's)",
                                                     ge=0, le=60_000)


@dataclass(frozen=True, kw_only=True)
class CanopenParams(CanBusKeys):
    """``[driver.canopen]``: the python-can bus, the timeouts (ms, as the drives' settings
    are) and the drives per joint."""

    interface: str = setting("socketcand", "python-can's: socketcand, socketcan, pcan, ...")
    channel: str = setting("can0", "the bus (socketcand's or SocketCAN's)")
    bitrate: int | None = setting(None, "bit/s, if the interface sets it; unset: the bus's",
                                  ge=1000, le=8_000_000)
    host: str = setting("127.0.0.1", "socketcand: the server's host")
    port: int = setting(29536, "socketcand: its port (a spawned one: any free)", ge=0,
                        le=65535)
    spawn_emulator: bool = setting(False, "socketcand on loopback: start the emulated drives")
    sdo_timeout_ms: float = setting(500.0, "an SDO answer, and each state transition at open",
                                    gt=0.0, le=60_000.0)
    boot_timeout_ms: float = setting(2000.0, "the boot-up after NMT reset node", gt=0.0,
                                     le=60_000.0)
    heartbeat_ms: int = setting(100, "the drives' heartbeat producer time (0x1017)", ge=1,
                                le=60_000)
    heartbeat_timeout_ms: float | None = setting(None, "no heartbeat this long: lost (unset: "
                                                       "three heartbeat periods)",
                                                 gt=0.0, le=60_000.0)
    tpdo_timeout_ms: float = setting(50.0, "realtime: the TPDOs of a SYNC within this",
                                     gt=0.0, le=60_000.0)
    lockstep_timeout_ms: float = setting(2000.0, "lockstep: wall time to wait for the TPDOs",
                                         gt=0.0, le=60_000.0)
    stop_timeout_ms: float = setting(1000.0, "the safe stop: Switch On Disabled within this",
                                     gt=0.0, le=60_000.0)
    joints: dict[str, JointNode] = field(default_factory=dict)


def parse(s: Section) -> CanopenParams:
    """``[driver.canopen]`` and its joints' tables; finishes ``s``."""
    bus = read_bus_keys(CanopenParams, s)
    joints: dict[str, JointNode] = {}
    ids: set[int] = set()
    for name, j in s.section("joints", required=True).tables():
        node = read_settings(JointNode, j)
        if node.mode not in MODE_INTERFACES:
            raise j.error("mode", f"{node.mode} is no cyclic synchronous mode (10 torque, 9 "
                                  "velocity, 8 position)")
        take_id(j, "node_id", node.node_id, ids)
        if node.following_error_window is not None and node.mode != co.CYCLIC_SYNCHRONOUS_POSITION:
            raise j.error("following_error_window", "only cyclic synchronous position (mode 8) "
                                                    "checks a following error")
        if node.eds is not None:
            path = Path(node.eds)
            if not path.is_absolute():
                path = Path(s.file).resolve().parent / path
            if not path.is_file():
                raise j.error("eds", f"no such file: {path}")
            node = JointNode(node.node_id, str(path), node.mode, node.following_error_window,
                             node.following_error_timeout_ms)
        j.finish()
        joints[name] = node
    params = read_settings(CanopenParams, s, **bus, joints=joints)
    s.finish()
    return params


class CanopenDriver(BusDriver):
    """CiA 402 drives over ``canopen``; see the module docstring."""

    kind = "canopen"
    server_args = ("--kind", "cia402")
    parse = staticmethod(parse)
    keys = CanopenParams
    tables = {"joints.NAME": JointNode}
    reports_si = True  # the drives' positions and speeds (their factors), not the rig's sensors

    @classmethod
    def joint_interfaces(cls, params: Any, joints: Sequence[str]) -> list[tuple[str, ...]]:
        """Each joint takes its mode's interface: torque (10), velocity (9), position (8)."""
        return [(MODE_INTERFACES[params.joints[n].mode],) if n in params.joints
                else tuple(MODE_INTERFACES.values()) for n in joints]

    @classmethod
    def interface_key(cls, joint: str) -> str:
        return f"driver.canopen.joints.{joint}.mode"

    def __init__(self, params: CanopenParams, config: Any) -> None:
        names = self.joint_names(params, config)
        self.params = params
        self.config = config
        self.names = names
        self.nodes = [params.joints[n] for n in names]
        self.lockstep = config.run.clock == "lockstep"
        self.period = config.run.period
        self.network: canopen.Network | None = None
        self.server: EmulatorProcess | None = None
        self.exchange: co.CyclicExchange | None = None
        self.drives: list[co.OpenDrive] = []
        self.feedback: list[co.Feedback] = []
        self.ticks = 0
        self._synced = False  # a SYNC since the last read
        self._last_sync = 0.0
        self._opened_at = 0.0
        self.stats = {"syncs": 0, "rpdos": 0}

    def _where(self, i: int) -> str:
        return f"joint {self.names[i]} (node {self.nodes[i].node_id})"

    # ------------------------------------------------------------------ open / close


    def open(self) -> None:
        p = self.params
        port = self.server_port()
        network = canopen.Network()
        _, where = open_bus(p, port, p.sdo_timeout_ms * 1e-3, network.connect)
        self.network, self.where = network, where
        drives = []
        for i, joint in enumerate(self.nodes):
            node = network.add_node(joint.node_id, joint.eds or shipped_eds())
            node.sdo.RESPONSE_TIMEOUT = p.sdo_timeout_ms * 1e-3
            try:
                units = co.read_units(node) if joint.following_error_window else None
                window = (round(joint.following_error_window * units.increments_per_rad)
                          if units is not None and joint.following_error_window else None)
                config = co.DriveConfig(mode=joint.mode, cycle=self.period,
                                        heartbeat_ms=p.heartbeat_ms,
                                        following_error_window=window,
                                        following_error_timeout_ms=joint.following_error_timeout_ms,
                                        timeout=p.sdo_timeout_ms * 1e-3)
                drives.append(co.open_drive(network, node, config,
                                            boot_timeout=p.boot_timeout_ms * 1e-3))
            except co.Cia402Error as exc:
                raise DriverError(f"{self._where(i)} on {where}: {_after_node(exc)}") from None
        self.drives = drives
        hb = p.heartbeat_timeout_ms * 1e-3 if p.heartbeat_timeout_ms is not None else None
        self.exchange = co.CyclicExchange(network, drives, heartbeat_timeout=hb)
        self.ticks = 0
        self._opened_at = time.monotonic()
        self._send_commands([co.hold_target(d, None) for d in drives])  # proves the PDOs
        self.feedback = self._collect("at open, holding the joint")
        for i, d in enumerate(drives):
            u = d.units
            print(f"canopen: {self._where(i)} in {co.MODES[d.config.mode]}: "
                  f"{u.increments_per_turn:g} increments a motor turn, gear {u.gear_ratio:g} "
                  f"({1e3 / u.increments_per_rad:.3g} mrad), rated torque "
                  f"{u.rated_torque:g} N m", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.exchange is not None:
            self.exchange.close()
            self.exchange = None
        if self.network is not None:
            try:
                self.network.disconnect()
            except Exception:  # noqa: BLE001 - closing a dead link must not hide the reason
                pass
            self.network = None
        self.stop_server()

    # ------------------------------------------------------------------ the tick

    def read(self) -> Sample:
        if self._synced:
            timeout = self.params.lockstep_timeout_ms if self.lockstep else \
                self.params.tpdo_timeout_ms
            self.feedback = self._collect(f"of tick {self.ticks}", timeout * 1e-3)
            self._synced = False
        positions, velocities, raw = [], [], []
        for d, fb in zip(self.drives, self.feedback):
            positions.append(d.units.position(fb.position - d.position))
            velocities.append(d.units.velocity(fb.velocity))
            raw.append((fb.statusword, fb.position, fb.velocity, fb.torque))
        return Sample(self.sample_time(), positions, velocities, tuple(raw))

    def write(self, commands: Sequence[float]) -> None:
        targets = []
        for d, value in zip(self.drives, commands):
            value = value if value == value else 0.0  # NaN: the safe value
            u, mode = d.units, d.config.mode
            if mode == co.CYCLIC_SYNCHRONOUS_TORQUE:
                targets.append(_clamp(u.per_mille(value), 16))
            elif mode == co.CYCLIC_SYNCHRONOUS_VELOCITY:
                targets.append(_clamp(u.velocity_value(value), 32))
            else:
                targets.append(_clamp(u.increments(value) + d.position, 32))
        self._send_commands(targets)
        self.ticks += 1

    def _send_commands(self, targets: Sequence[int],
                       controlwords: Sequence[int] | None = None) -> None:
        exchange = self.exchange
        if exchange is None:
            raise DriverError("the CAN bus is not open")
        words = controlwords or [co.ENABLE_OPERATION] * len(targets)
        try:
            for d, cw, target in zip(self.drives, words, targets):
                exchange.send(d, cw, target)
            exchange.sync()
        except (can.CanError, OSError) as exc:
            raise DriverError(f"CAN send failed ({self.where}): {one_line(exc)}") from None
        self.stats["rpdos"] += len(targets)
        self.stats["syncs"] += 1
        self._synced = True
        self._last_sync = time.monotonic()

    def _collect(self, when: str, timeout: float | None = None) -> list[co.Feedback]:
        exchange = self.exchange
        assert exchange is not None
        if timeout is None:
            timeout = max(self.params.lockstep_timeout_ms if self.lockstep
                          else self.params.tpdo_timeout_ms, self.params.sdo_timeout_ms) * 1e-3
        try:
            return exchange.wait(timeout)
        except co.Cia402Error as exc:
            i = next((k for k, d in enumerate(self.drives) if d.node_id == exc.node_id), 0)
            raise DriverError(f"{self._where(i)} {when}: {_after_node(exc)}") from None

    def counters(self) -> dict[str, int]:
        return dict(self.stats)

    def voltage_bounds(self) -> list[float]:
        """The largest command each drive's target can carry, in the joint's unit."""
        out = []
        for d in self.drives:
            u, mode = d.units, d.config.mode
            if mode == co.CYCLIC_SYNCHRONOUS_TORQUE:
                out.append(u.torque(2**15 - 1))
            elif mode == co.CYCLIC_SYNCHRONOUS_VELOCITY:
                out.append(abs(u.velocity(2**31 - 1)))
            else:
                out.append(math.inf)
        return out

    # ------------------------------------------------------------------ the safe stop

    def safe_stop(self) -> str | None:
        """Quick stop, then disable voltage, one SYNC a period, until every statusword shows
        Switch On Disabled (or Fault) or for ``stop_timeout_ms``. Never raises."""
        exchange = self.exchange
        if exchange is None or not self.drives:
            return None
        p = self.params
        start = time.monotonic()
        cycles = max(1, math.ceil(p.stop_timeout_ms * 1e-3 / self.period))
        timeout = (p.lockstep_timeout_ms if self.lockstep else p.tpdo_timeout_ms) * 1e-3
        paced = _PacedSync(exchange, 0.0 if self.lockstep else self.period, self._last_sync)
        try:
            results = co.safe_stop(paced, cycles, timeout)  # type: ignore[arg-type]
        except Exception as exc:  # noqa: BLE001 - the stop never raises; it says what failed
            return f"safe stop not confirmed: {exc}"
        finally:
            self._synced = False
        took = (time.monotonic() - start) * 1e3
        names = {d.node_id: self._where(i) for i, d in enumerate(self.drives)}
        done = [names[r.node_id] for r in results if r.confirmed]
        if len(done) == len(results):
            states = ", ".join(f"{names[r.node_id]} {co.state_of(r.statusword or 0)}"
                               for r in results)
            return (f"safe stop confirmed: quick stop then disable voltage, the statusword of "
                    f"{states} after {took:.0f} ms")
        failed = "; ".join(f"{names[r.node_id]}: {_after_node_text(r.reason)}"
                           for r in results if not r.confirmed)
        return (f"safe stop not confirmed within {p.stop_timeout_ms:g} ms "
                f"(driver.canopen.stop_timeout_ms): {failed}")


class _PacedSync:
    """The exchange of a safe stop: its SYNCs one period apart (realtime; the drive's ramp runs
    in its own time), everything else the exchange's."""

    def __init__(self, exchange: co.CyclicExchange, period: float, last: float) -> None:
        self._exchange, self._period, self._last = exchange, period, last

    def __getattr__(self, name: str) -> Any:
        return getattr(self._exchange, name)

    def sync(self) -> None:
        wait = self._last + self._period - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        self._last = time.monotonic()
        self._exchange.sync()


def _clamp(value: int, bits: int) -> int:
    top = 2 ** (bits - 1) - 1
    return max(-top, min(top, value))


def _after_node(exc: co.Cia402Error) -> str:
    return _after_node_text(str(exc))


def _after_node_text(text: str) -> str:
    """A Cia402Error's text without its ``node N: `` (the driver names the joint and node)."""
    head, sep, rest = text.partition(": ")
    return rest if sep and head.startswith("node ") else text
