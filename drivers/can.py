"""The ``can`` driver: joints on VESC-compatible motor drives over a CAN bus (python-can only).

The bus is ``can.Bus(interface, channel, ...)`` from ``[driver.can]``: ``socketcand`` (with
``host``/``port``: the emulated drive of :mod:`emulator.can_server`, or a real socketcand),
``socketcan`` (a real bus: ``interface = "socketcan"``, ``channel = "can0"``), ``virtual``
(in-process tests) or any other python-can interface; the code below is the same for all.

Per joint (``[driver.can.joints.<joint>]``, :class:`rtloop.wire.vesc.JointDrive`) a drive: its
controller id, the gear ratio (motor turns per joint turn), the sign, the motor's pole pairs
(:class:`rtloop.wire.vesc.Mounting`), and where the joint's position comes from
(``position_source``; what the firmware's values are: :mod:`rtloop.wire.vesc`):

- ``"tachometer"`` (the default; any BLDC or FOC drive, with or without sensors): STATUS_5's
  count of 60-degree electrical steps, ``6 x pole_pairs x gear_ratio`` per joint turn; it never
  aliases (the firmware counts in its control interrupt). A brushed motor's (``motor_type =
  "dc"``) tachometer does not count: use pid_pos with an encoder there.
- ``"pid_pos"`` (only with ``encoder = true``: without one the firmware sends the *electrical*
  phase): STATUS_4's encoder angle, ``p_pid_ang_div`` as set on the drive, unwrapped from status
  to status; a shaft that may turn more than a quarter of pid_pos's period between two status
  frames (from STATUS's ERPM) is a DriverError, not a silent jump. The drive's ``p_pid_offset``
  only moves pid_pos's zero, which the driver does not use (below).
- ``"both"``: pid_pos, cross-checked every tick against the tachometer: both measure the motor
  angle, so they agree within one tachometer step; more than two is a DriverError (a status
  rate too low for an unwrap, a drive without the encoder, another ``p_pid_ang_div``).

The joint's zero is where it is at open (neither value has a zero that is the joint's: the
tachometer counts from the drive's boot, a single-turn encoder repeats every motor turn). One line
at open says which source and resolution each joint uses. Velocity is STATUS's ERPM / pole
pairs (a DC motor's: its encoder's RPM, reversed, ``mcpwm.c``); everything goes through the
gear and the sign.

- open: the bus; on the emulator's path (``virtual``, or ``socketcand`` on loopback) the rtloop
  hello (:func:`rtloop.wire.vesc.encode_hello`), which the emulated drive answers with its clock: in
  another clock than the run's it is refused, in the same it starts the run from rest; then a
  PING to every drive (each must PONG within ``ping_timeout_ms``) and a full status set from
  each: a drive that sends none is set as a stock VESC is, and the message says which VESC Tool
  setting enables them; realtime, the status rate must be at least the loop rate. The supply
  V_in they report then is the nominal V_in. The driver's ``voltage_bounds()`` is ``V_in x`` the
  duty limit, and the safety envelope refuses a ``vmax`` above ``max_duty x V_in`` (the firmware
  clamps at 0.95) with a config error (exit 2): the run would clip silently.
- write: ``duty = sign * V / V_in`` (V_in from the drive's last STATUS_5) as SET_DUTY, and
  ``|duty| <= min(max_duty, vmax / nominal V_in)`` whatever V_in a frame claims: a spoofed or
  sagging V_in can make the drive apply less than asked, never more than ``vmax``. A V_in
  outside ``v_in_range`` or changing faster than ``v_in_rate`` between two STATUS_5 frames is a
  DriverError (exit 3) with the reason: a faulty supply or a frame that is not the drive's.
- lockstep (the emulated drive only: a real bus is refused with the config, before anything is
  opened, :attr:`CanParams.steppable`): after each command the driver waits for fresh STATUS,
  STATUS_4 and STATUS_5 from every drive (the emulator steps one period per command and then
  answers; see :mod:`emulator.can_drive`); no answer within ``lockstep_timeout_ms`` of wall
  time is a silent drive. realtime: read takes the latest frames without waiting (status older
  than 3 periods is waited for); a drive whose last status is older than ``status_timeout_ms``
  is silent.
- A silent drive, a lost link or a failing send raise :class:`rtloop.errors.DriverError`
  (exit code 3). safe_stop sends duty 0 to every drive each period until each reports duty 0 in
  its STATUS or for ``command_timeout_ms`` (the drive's own timeout, which covers a controller
  that dies), whatever the bus says meanwhile (a failed send, a spoofed V_in: counted, not the
  end of the stop), says which, and never raises; close ends the socketcand link in order,
  after the last frame.
- Frames that are not for this driver (other ids, standard frames, wrong lengths) are ignored
  and counted in ``stats``.

With ``spawn_emulator = true`` and a socketcand bus on a loopback host, open starts
``python -m emulator.can_server`` as a child (:class:`rtloop.system.launch.EmulatorProcess`) and
close stops it; on any other bus the key does nothing, so ``interface = "socketcan"``,
``channel = "can0"`` and the realtime clock are the only changes a real drive needs (the docs'
VESC how-to: "Then a real VESC").
"""

from __future__ import annotations

import math
import select
import socket
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import can

from drivers.base import CanBusKeys, Sample
from drivers.bus import FrameBusDriver, one_line, read_bus_keys, take_id
from rtloop.errors import DriverError
from rtloop.settings.declare import Section, read_settings, setting
from rtloop.system.launch import EmulatorProcess
from rtloop.wire import vesc

# What enables the status frames on a VESC (App Settings > General in VESC Tool).
STATUS_SETTING = ("VESC Tool, App Settings > General: CAN Messages Rate 1 = STATUS 1, 4 and 5 "
                  "(can_status_msgs_r1 = 0x19), CAN Status Rate 1 >= {rate:g} Hz (the loop rate)")


@dataclass(frozen=True, kw_only=True)
class CanParams(vesc.CanLink, CanBusKeys):
    """``[driver.can]``: the python-can bus (:class:`rtloop.wire.vesc.CanLink`, which the
    emulated drive reads too), the timeouts, the host's bounds on what it sends and accepts,
    and the drives per joint (``[driver.can.joints.<joint>]``). The timeouts are written in ms
    as the drives' settings are; the properties give them in s."""

    ping_timeout_ms: float = setting(1000.0, "open: each drive must PONG within this",
                                     gt=0.0, le=60_000.0)
    status_timeout_ms: float = setting(100.0, "realtime: no status this long: silent",
                                       gt=0.0, le=60_000.0)
    lockstep_timeout_ms: float = setting(2000.0, "lockstep: wall time to wait for a status",
                                         gt=0.0, le=60_000.0)
    # The drives' own command timeout (VESC app setting timeout_msec, 1000 ms by default): a
    # safe stop the drive does not confirm is repeated this long, after which the drive
    # releases its motor by itself.
    command_timeout_ms: float = setting(1000.0, "the drives' own (VESC Tool: Timeout)",
                                        gt=0.0, le=60_000.0)
    # The host's bound, not the firmware's: [emulator.can] max_duty is the emulated drive's
    # l_max_duty, which clamps whatever comes.
    max_duty: float = setting(0.95, "the host's |duty| bound: vmax <= max_duty x V_in",
                              gt=0.0, le=1.0)
    # The default is the VESC firmware's own input limits (l_min_vin 8 V, l_max_vin 57 V:
    # MCCONF_L_MIN_VOLTAGE / MCCONF_L_MAX_VOLTAGE of vedderb/bldc motor/mcconf_default.h; a
    # board's hwconf may narrow them).
    v_in_range: tuple[float, ...] = setting((8.0, 57.0), "V, [min, max]: beyond, a driver fault",
                                            gt=0.0, le=1000.0, length=2)
    v_in_rate: float = setting(100.0, "V/s: the fastest plausible change of V_in",
                               gt=0.0, le=1e6)
    spawn_emulator: bool = setting(False, "socketcand on loopback: start the emulated drive")
    joints: dict[str, vesc.JointDrive] = field(default_factory=dict)

    @property
    def ping_timeout(self) -> float:
        """s: ``ping_timeout_ms``."""
        return self.ping_timeout_ms * 1e-3

    @property
    def status_timeout(self) -> float:
        """s: ``status_timeout_ms``."""
        return self.status_timeout_ms * 1e-3

    @property
    def lockstep_timeout(self) -> float:
        """s: ``lockstep_timeout_ms``."""
        return self.lockstep_timeout_ms * 1e-3

    @property
    def command_timeout(self) -> float:
        """s: ``command_timeout_ms``."""
        return self.command_timeout_ms * 1e-3



def parse(s: Section) -> CanParams:
    if s.has("emulator"):
        raise s.error("emulator", "the emulated drive's settings moved to [emulator.can]")
    bus = read_bus_keys(CanParams, s)
    joints: dict[str, vesc.JointDrive] = {}
    ids: set[int] = set()
    for name, j in s.section("joints", required=True).tables():
        drive = vesc.parse_joint_drive(j)
        take_id(j, "controller_id", drive.controller_id, ids)
        joints[name] = drive
    params = read_settings(CanParams, s, **bus, joints=joints)
    lo, hi = params.v_in_range
    if lo >= hi:
        raise s.error("v_in_range", f"must be [min, max] with min < max (got [{lo:g}, {hi:g}])")
    if params.host_id in ids:
        raise s.error("host_id", f"{params.host_id} is also a drive's controller_id")
    s.finish()
    return params


# V_in's resolution in STATUS_5 (int16, x 10): a change of one count is always plausible.
_V_IN_RESOLUTION = 0.1

_STATUS_BITS = {vesc.STATUS: 1, vesc.STATUS_4: 2, vesc.STATUS_5: 4}
_ALL_STATUS = 7
_STATUS_NAMES = ((1, "STATUS"), (2, "STATUS_4"), (4, "STATUS_5"))
_RATE_SETS = 6  # realtime, at open: the status rate is the mean over this many sets


class _DriveState:
    """What one drive last said, pid_pos unwrapped, and the values at open (the joint's zero)."""

    def __init__(self) -> None:
        self.fresh = 0  # bits of _STATUS_BITS received since the last command
        self.seen = 0  # bits of _STATUS_BITS ever received
        self.last_status = -math.inf  # monotonic time of the last status frame
        self.erpm = self.current = self.duty = 0.0
        self.pid_pos: float | None = None
        self.pid_unwrapped = 0.0  # deg of pid_pos, unwrapped from status to status
        self.pid_stamp: float | None = None  # timestamp of the last STATUS_4
        self.pid_step = 0.0  # largest |shaft turn| (pid_pos deg) possible between two STATUS_4
        self.tachometer = 0
        self.stamps5: list[float] = []  # timestamps of the first STATUS_5 frames (the rate)
        self.v_in = 0.0
        self.v_in_time: float | None = None  # when the last V_in came (s, see _v_in_now)
        self.pong: int | None = None  # hw type of the PONG
        self.tacho_zero = 0  # the tachometer at open
        self.pid_zero = 0.0  # pid_unwrapped at open


class CanDriver(FrameBusDriver):
    """VESC drives over python-can; see the module docstring."""

    kind = "can"
    server_module = "emulator.can_server"
    parse = staticmethod(parse)
    keys = CanParams
    tables = {"joints.joint1": vesc.JointDrive}
    command_interfaces = ("voltage",)  # a duty: the voltage it represents at V_in
    reports_si = True  # the drives' positions and speeds, not the rig's sensor chain

    def __init__(self, params: CanParams, config) -> None:
        names = self.joint_names(params, config)
        self.params = params
        self.config = config
        self.names = names
        self.mounts = [params.joints[n] for n in names]  # and their position sources
        self.vmax = [j.vmax for j in config.joints]
        # |duty| <= min(max_duty, vmax / nominal V_in) per joint, set at open.
        self.duty_limit = [params.max_duty] * len(names)
        self.lockstep = config.run.clock == "lockstep"
        self.period = config.run.period
        self._index = {m.controller_id: i for i, m in enumerate(self.mounts)}
        self.bus: can.BusABC | None = None
        self.server: EmulatorProcess | None = None
        self.ticks = 0
        self.stats = {"frames_in": 0, "frames_out": 0, "foreign": 0, "malformed": 0,
                      "stop_errors": 0}
        self._stop_error = ""  # the last of the safe stop's stop_errors
        self._states = [_DriveState() for _ in self.mounts]
        self._opened_at = 0.0
        self._hello: tuple[str, float, bool] | None = None  # the emulated drive's clock,
        # period and whether it is busy with another run
        self._opening = False  # the hello's reply is taken only while opening

    # ------------------------------------------------------------------ open / close


    def open(self) -> None:
        p = self.params
        port = self.server_port()
        where = self._open_bus(port, p.ping_timeout, p.tcp_tune)
        self._states = [_DriveState() for _ in self.mounts]
        self._hello = None
        self._opening = True
        self.ticks = 0
        self._opened_at = time.monotonic()
        clock = self.config.run.clock
        if self.steppable:  # the emulated drive answers, and starts the run from rest
            self._send(vesc.frame_id(vesc.RTLOOP_HELLO, vesc.BROADCAST_ID),
                       vesc.encode_hello(clock, self.period))
        for mount in self.mounts:
            self._send(vesc.frame_id(vesc.PING, mount.controller_id), vesc.encode_ping(p.host_id))
        if not self._receive_until(lambda: all(s.pong is not None for s in self._states),
                                   p.ping_timeout):
            missing = [f"{n} (id {m.controller_id})" for n, m, s in
                       zip(self.names, self.mounts, self._states) if s.pong is None]
            raise DriverError(f"no PONG within {p.ping_timeout * 1e3:g} ms from the drive of "
                              f"{', '.join(missing)} on {where}: is it powered, on this bus, "
                              "with this controller id (VESC Tool: App Settings > General > "
                              "VESC ID)?")
        self._check_hello(where, clock)
        self._wait_until_free(where, clock)
        self._wait_open_status(where)
        for i, (vmax, state) in enumerate(zip(self.vmax, self._states)):
            nominal = max(state.v_in, _V_IN_RESOLUTION)  # in v_in_range: _handle checked it
            self.duty_limit[i] = min(p.max_duty, vmax / nominal)
        for i, s in enumerate(self._states):
            if s.v_in < 1.0:
                raise DriverError(f"joint {self.names[i]}: the drive reports V_in = "
                                  f"{s.v_in:.1f} V: no motor supply")
            s.tacho_zero, s.pid_zero = s.tachometer, s.pid_unwrapped
        self._opening = False
        print("can: position " + "; ".join(self.describe_position(i)
                                           for i in range(len(self.mounts))),
              file=sys.stderr, flush=True)

    def describe_position(self, i: int) -> str:
        """``joint1 (id 1) from the tachometer, 5040 counts/turn (1.25 mrad)``."""
        m = self.mounts[i]
        counts = m.counts_per_joint_turn
        text = (f"{self.names[i]} (id {m.controller_id}) from the tachometer, 6 x "
                f"{m.pole_pairs} pole pairs x gear {m.gear_ratio:g} = {counts:g} counts/turn "
                f"({2e3 * math.pi / counts:.3g} mrad)")
        if m.uses_pid_pos:
            pid_res = math.radians(1.0 / vesc.PID_POS_SCALE) * m.p_pid_ang_div / m.gear_ratio
            text = (f"{self.names[i]} (id {m.controller_id}) from the encoder's pid_pos "
                    f"(ang_div {m.p_pid_ang_div:g}, gear {m.gear_ratio:g}: "
                    f"{pid_res * 1e3:.3g} mrad"
                    + (", a DC motor)" if m.motor_type == "dc" else ")"))
            if m.position_source == "both":
                text += f", checked against the tachometer ({counts:g} counts/turn)"
        return text

    def _wait_until_free(self, where: str, clock: str) -> None:
        """The emulated drive serving another run answers "busy": ask again until it is free
        (the run before has just ended) or ``ping_timeout``, then refuse."""
        deadline = time.monotonic() + self.params.ping_timeout
        while self._hello is not None and self._hello[2]:
            if time.monotonic() >= deadline:
                raise DriverError(f"the emulated drive on {where} is serving another run (its "
                                  "commands keep coming): one run at a time per drive")
            self._hello = None
            self._send(vesc.frame_id(vesc.RTLOOP_HELLO, vesc.BROADCAST_ID),
                       vesc.encode_hello(clock, self.period))
            self._receive_until(lambda: self._hello is not None, 0.05)
            if self._hello is None or self._hello[2]:
                time.sleep(0.05)

    def _check_hello(self, where: str, clock: str) -> None:
        """The emulated drive's clock must be the run's (as the DAQ emulator's hello)."""
        if not self.steppable:
            return
        if self._hello is None:
            if self.lockstep:
                raise DriverError(f"no answer to the rtloop hello on {where}: the drives are "
                                  "not rtloop's emulated drive, and a real drive cannot be "
                                  'stepped: use clock = "realtime"')
            return  # a real socketcand with real drives behind it, in realtime: fine
        theirs, period, _ = self._hello
        if theirs != clock or (self.lockstep and abs(period - self.period) > 1e-6):
            its = f"the {theirs} clock" + (f" at {period * 1e3:g} ms" if theirs == "lockstep"
                                           else "")
            raise DriverError(f"the emulated drive on {where} runs {its}, this run the {clock} "
                              f"clock at {self.period * 1e3:g} ms: start it with --clock "
                              f"{clock} (and the run's period)")

    def _wait_open_status(self, where: str) -> None:
        """A full status set from every drive; realtime, a few, to see the rate (their mean
        interval: one late frame of a loaded sender does not refuse the run)."""
        p = self.params
        rate = 1.0 / self.period
        timeout = max(p.ping_timeout, p.status_timeout)
        states = self._states
        if not self._receive_until(lambda: all(s.seen == _ALL_STATUS for s in states), timeout):
            for name, mount, s in zip(self.names, self.mounts, states):
                if s.seen != _ALL_STATUS:
                    missing = ", ".join(n for bit, n in _STATUS_NAMES if not s.seen & bit)
                    raise DriverError(
                        f"the drive of joint {name} (id {mount.controller_id}) on {where} is "
                        f"silent: no {missing} within {timeout * 1e3:g} ms of its PONG; a "
                        "stock VESC sends no status at all: enable them in "
                        + STATUS_SETTING.format(rate=rate))
        if self.lockstep:
            return
        if not self._receive_until(lambda: all(len(s.stamps5) >= _RATE_SETS for s in states),
                                   timeout):
            slow = [n for n, s in zip(self.names, states) if len(s.stamps5) < _RATE_SETS]
            raise DriverError(f"the drive of joint {', '.join(slow)} sent fewer than "
                              f"{_RATE_SETS} status sets in {timeout * 1e3:g} ms: set "
                              + STATUS_SETTING.format(rate=rate))
        for name, s in zip(self.names, states):
            interval = (s.stamps5[-1] - s.stamps5[0]) / (len(s.stamps5) - 1)
            if interval > 1.5 * self.period:
                raise DriverError(f"the drive of joint {name} sends its status every "
                                  f"{interval * 1e3:.3g} ms, the loop runs every "
                                  f"{self.period * 1e3:g} ms: set "
                                  + STATUS_SETTING.format(rate=rate))

    def _wait_fresh(self) -> None:
        """Realtime: status older than 3 periods (2 status sets at least: open refuses a drive
        slower than 1.5 periods) is a stalled drive, not a late one: wait for the next (until
        ``status_timeout``; read then calls the drive silent), so a frozen position never
        reaches the loop as the measurement of a frozen sensor."""
        stale = 3.0 * self.period
        states = self._states
        oldest = min(s.last_status for s in states)
        now = time.monotonic()
        if now - oldest <= stale:
            return
        self._receive_until(lambda: all(time.monotonic() - s.last_status <= stale
                                        for s in states),
                            oldest + self.params.status_timeout + 1e-3 - now)

    def _end_link(self, timeout: float = 0.2) -> None:
        """Close a socketcand link in order (before ``close`` shuts the bus down): our FIN goes
        after the last frames we sent, then what the server still sends is read until it
        closes too (at most ``timeout``).

        python-can's socketcand client closes its socket as it is; a socket closed with unread
        data sends a reset, which may overtake (and discard) our last frames at the server.
        The client keeps its socket private: reached by its mangled name, only here.
        """
        sock = getattr(self.bus, "_SocketCanDaemonBus__socket", None)
        if not isinstance(sock, socket.socket):
            return
        try:
            sock.shutdown(socket.SHUT_WR)
            deadline = time.monotonic() + timeout
            while (remaining := deadline - time.monotonic()) > 0:
                ready, _, _ = select.select([sock], [], [], remaining)
                if ready and not sock.recv(65536):
                    return  # the server has read everything and closed
        except OSError:
            pass

    # ------------------------------------------------------------------ the tick

    def read(self) -> Sample:
        p = self.params
        if self.lockstep:
            self._wait_status(f"after the command of tick {self.ticks}", p.lockstep_timeout)
        else:
            self._drain()
            self._wait_fresh()
            now = time.monotonic()
            for name, mount, s in zip(self.names, self.mounts, self._states):
                if now - s.last_status > p.status_timeout:
                    raise DriverError(f"the drive of joint {name} (id {mount.controller_id}) "
                                      f"is silent: no status for {p.status_timeout * 1e3:g} ms")
        positions, velocities, raw = [], [], []
        for i, (mount, s) in enumerate(zip(self.mounts, self._states)):
            positions.append(mount.joint_position(self._motor_degrees(i)))
            # A DC motor's "ERPM" is its encoder's RPM from pll_run(-angle): the sign flips.
            dc = self.mounts[i].motor_type == "dc"
            velocities.append(mount.joint_velocity(-s.erpm if dc else s.erpm))
            raw.append((s.erpm, s.pid_pos, s.tachometer, s.duty, s.v_in))
        return Sample(self.sample_time(), positions, velocities, tuple(raw))

    def voltage_bounds(self) -> list[float]:
        """``V_in x`` the duty limit per joint: what the duty sent can represent at this V_in."""
        return [limit * s.v_in for limit, s in zip(self.duty_limit, self._states)]

    def write(self, voltages: Sequence[float]) -> None:
        for mount, s, v, limit in zip(self.mounts, self._states, voltages, self.duty_limit):
            s.fresh = 0
            duty = mount.sign * v / s.v_in if s.v_in > 0.0 else 0.0
            # the last line, whatever V_in a frame claimed and whatever V reached us
            duty = limit if duty > limit else -limit if duty < -limit else duty
            self._send(vesc.frame_id(vesc.SET_DUTY, mount.controller_id),
                       vesc.encode_set_duty(duty if duty == duty else 0.0))
        self.ticks += 1

    def safe_stop(self) -> str | None:
        """Duty 0 to every drive each period, until each confirms it in its STATUS (duty 0
        reported) or until the drives' command timeout, whatever the bus says meanwhile: a
        send or receive that fails, or a frame that fails its checks (another node's, a
        spoofed or faulty V_in), is counted (``stats["stop_errors"]``) and the stop goes on,
        since a lost duty 0 leaves the last duty on the motor until that timeout. Returns what
        happened, in one line. Never raises."""
        if self.bus is None:
            return None
        p = self.params
        names = [f"{n} (id {m.controller_id})" for n, m in zip(self.names, self.mounts)]
        start = time.monotonic()
        deadline = start + p.command_timeout
        confirmed = [False] * len(self.mounts)
        self.stats["stop_errors"], self._stop_error = 0, ""
        for s in self._states:
            s.fresh = 0
        while True:
            for mount, done in zip(self.mounts, confirmed):
                if done:
                    continue
                try:
                    self.bus.send(can.Message(
                        arbitration_id=vesc.frame_id(vesc.SET_DUTY, mount.controller_id),
                        data=vesc.encode_set_duty(0.0), is_extended_id=True))
                except Exception as exc:  # noqa: BLE001 - counted; sent again next period
                    self._count_stop_error(f"send: {one_line(exc)}")
            if self.ticks == 0:  # no command was ever sent: nothing to take back
                return None
            self._confirm(confirmed, min(time.monotonic() + self.period, deadline))
            errors = self.stats["stop_errors"]
            ignored = (f"; {errors} failed send{'s' if errors > 1 else ''} or bad frame"
                       f"{'s' if errors > 1 else ''} on the way, gone past (the last: "
                       f"{self._stop_error})") if errors else ""
            if all(confirmed):
                return (f"safe stop confirmed: the drive of {', '.join(names)} reported duty 0 "
                        f"after {(time.monotonic() - start) * 1e3:.0f} ms{ignored}")
            if time.monotonic() >= deadline:
                silent = [n for n, done in zip(names, confirmed) if not done]
                return (f"safe stop not confirmed: no status with duty 0 from the drive of "
                        f"{', '.join(silent)}; duty 0 sent every {self.period * 1e3:g} ms for "
                        f"{p.command_timeout * 1e3:g} ms, the drive's command timeout, after "
                        f"which it releases its motor by itself{ignored}")

    def _count_stop_error(self, what: str) -> None:
        self.stats["stop_errors"] += 1
        self._stop_error = what

    def _confirm(self, confirmed: list[bool], until: float) -> None:
        """Read status frames until ``until`` or every drive has reported duty 0; what fails
        on the way (the link, a frame's checks) is counted, not raised."""
        while not all(confirmed) and (remaining := until - time.monotonic()) > 0:
            try:
                msg = self._recv(remaining)
                if msg is not None:
                    self._handle(msg)
            except Exception as exc:  # noqa: BLE001 - DriverError, or anything the bus raises
                self._count_stop_error(one_line(exc))
                msg = None
            if msg is None:
                time.sleep(min(remaining, 1e-3))  # a closed socket reads as "nothing", at once
                continue
            for i, s in enumerate(self._states):
                # A STATUS received since the stop was sent; duty is in steps of 1e-3.
                if s.fresh & _STATUS_BITS[vesc.STATUS] and abs(s.duty) < 5e-4:
                    confirmed[i] = True

    # ------------------------------------------------------------------ frames

    def _send(self, arbitration_id: int, data: bytes) -> None:
        """An extended frame to the bus (:meth:`FrameBusDriver._put`)."""
        self._put(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=True))

    def _receive_until(self, done, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while not done():
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return False
            msg = self._recv(remaining)
            if msg is not None:
                self._handle(msg)
        return True

    def _wait_status(self, when: str, timeout: float) -> None:
        states = self._states
        if self._receive_until(lambda: all(s.fresh == _ALL_STATUS for s in states), timeout):
            return
        silent = [f"{n} (id {m.controller_id})" for n, m, s in
                  zip(self.names, self.mounts, states) if s.fresh != _ALL_STATUS]
        raise DriverError(f"the drive of joint {', '.join(silent)} is silent: no STATUS, "
                          f"STATUS_4 and STATUS_5 within {timeout * 1e3:g} ms {when} (each "
                          f"tick needs them: {STATUS_SETTING.format(rate=1.0 / self.period)})")

    def _handle(self, msg: can.Message) -> None:
        self.stats["frames_in"] += 1
        if not msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            self.stats["foreign"] += 1
            return
        packet, controller_id = vesc.split_id(msg.arbitration_id)
        try:
            if packet == vesc.PONG:
                if controller_id != self.params.host_id:
                    self.stats["foreign"] += 1
                    return
                drive_id, hw_type = vesc.decode_pong(msg.data)
                i = self._index.get(drive_id)
                if i is None:
                    self.stats["foreign"] += 1
                    return
                self._states[i].pong = hw_type
                return
            if packet == vesc.RTLOOP_HELLO_REPLY:
                if not self._opening or self._hello is not None:  # one, at open: a stray
                    self.stats["foreign"] += 1  # reply mid-run must not reset the unwrap
                    return
                self._hello = vesc.decode_hello_reply(msg.data)
                for s in self._states:  # what came before is the previous run's; keep PONGs
                    s.fresh = s.seen = 0
                    s.stamps5.clear()
                    s.pid_pos = s.pid_stamp = None
                return
            i = self._index.get(controller_id)
            bit = _STATUS_BITS.get(packet)
            if i is None or bit is None:  # another node's frame, or a command on the bus
                self.stats["foreign"] += 1
                return
            s = self._states[i]
            if packet == vesc.STATUS:
                status = vesc.decode_status(msg.data)
                s.erpm, s.current, s.duty = status.erpm, status.current, status.duty
            elif packet == vesc.STATUS_4:
                self._unwrap(i, vesc.decode_status_4(msg.data).pid_pos, msg.timestamp)
            else:
                status5 = vesc.decode_status_5(msg.data)
                self._check_v_in(i, status5.v_in)
                s.tachometer, s.v_in = status5.tachometer, status5.v_in
                if len(s.stamps5) < _RATE_SETS:
                    s.stamps5.append(msg.timestamp)
        except vesc.FrameError:
            self.stats["malformed"] += 1
            return
        s.fresh |= bit
        s.seen |= bit
        s.last_status = time.monotonic()

    def _check_v_in(self, i: int, v_in: float) -> None:
        """A STATUS_5's V_in must lie in ``v_in_range`` and move no faster than ``v_in_rate``
        (plus one count) since the last: else it is not the drive's supply. DriverError."""
        p, s = self.params, self._states[i]
        now = self.ticks * self.period if self.lockstep else time.monotonic()
        lo, hi = p.v_in_range
        where = f"the drive of joint {self.names[i]} (id {self.mounts[i].controller_id})"
        if not lo <= v_in <= hi:
            raise DriverError(f"{where} reports V_in = {v_in:.1f} V, outside the plausible "
                              f"{lo:g}..{hi:g} V (driver.can.v_in_range): a faulty supply or a "
                              "frame that is not the drive's")
        if s.v_in_time is not None:
            allowed = p.v_in_rate * (now - s.v_in_time) + _V_IN_RESOLUTION + 1e-9
            if abs(v_in - s.v_in) > allowed:
                raise DriverError(f"{where} reports V_in = {v_in:.1f} V, {s.v_in:.1f} V "
                                  f"{(now - s.v_in_time) * 1e3:.0f} ms before: faster than "
                                  f"{p.v_in_rate:g} V/s (driver.can.v_in_rate), a faulty supply "
                                  "or a frame that is not the drive's")
        s.v_in_time = now

    def _unwrap(self, i: int, pid_pos: float, stamp: float) -> None:
        """pid_pos unwrapped; how far the shaft may have turned since the last one (ERPM)."""
        s, mount = self._states[i], self.mounts[i]
        if s.pid_pos is None:
            s.pid_unwrapped = pid_pos
        else:
            s.pid_unwrapped += (pid_pos - s.pid_pos + 180.0) % 360.0 - 180.0
            gap = self.period if self.lockstep or s.pid_stamp is None else stamp - s.pid_stamp
            gap = gap if 0.0 < gap < 10.0 else self.period
            motor_deg_per_s = abs(s.erpm) / mount.pole_pairs * 6.0  # RPM * 360 / 60
            s.pid_step = max(s.pid_step, motor_deg_per_s * gap / self.mounts[i].p_pid_ang_div)
        s.pid_pos, s.pid_stamp = pid_pos, stamp

    def _motor_degrees(self, i: int) -> float:
        """The motor angle (deg) since open, from the joint's position source."""
        s, mount, name = self._states[i], self.mounts[i], self.names[i]
        tacho = (s.tachometer - s.tacho_zero) * mount.tacho_step
        if not mount.uses_pid_pos:
            return tacho
        if s.pid_step > 90.0:
            raise DriverError(f"joint {name}: the shaft turns {s.pid_step:.0f} degrees of "
                              "pid_pos between two status frames, more than a quarter of its "
                              "turn: the status rate is too low for the shaft speed to unwrap "
                              "pid_pos (raise CAN Status Rate 1, or use the tachometer)")
        pid = (s.pid_unwrapped - s.pid_zero) * mount.p_pid_ang_div
        if mount.position_source == "both" and abs(pid - tacho) > 2.0 * mount.tacho_step:
            raise DriverError(f"joint {name}: pid_pos and the tachometer disagree by "
                              f"{pid - tacho:+.1f} motor degrees (more than two tachometer "
                              f"steps of {mount.tacho_step:.3g}): the status rate is too low "
                              "for the shaft speed, or the drive has no encoder, or another "
                              f"p_pid_ang_div than {mount.p_pid_ang_div:g}")
        return pid
