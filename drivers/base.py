"""The driver protocol: how the loop reads the joints and writes the voltages.

A driver is opened once, then each tick ``read()`` returns a :class:`Sample` and ``write()``
applies the voltages (already within the safety envelope, :mod:`rtloop.core.envelope`: +-Vmax of
eq. (9), and within ``voltage_bounds()``, what the driver says its hardware can apply: the
card's D/A range through the amplifier's gain and offset, within its supply; a drive's ``V_in
x`` its duty limit; known after ``open()``). ``motor_voltage()`` is what the motor then gets,
as the rig table says it (the D/A's resolution, the amplifier's dead band): what the log holds.
``safe_stop()`` writes zero volts whatever state the link is in and never raises; ``close()``
releases the link. A driver is a context manager (``close`` on exit). In the ``lockstep``
clock, ``write`` also advances the hardware (or its emulator) by exactly one period.

A driver says whether what it talks to can be stepped (:attr:`Driver.steppable`): an emulator
or an in-process plant can, a real bus or card cannot (its time is the world's). The ``lockstep``
clock with a driver that cannot be stepped is refused where the config is built
(:func:`drivers.registry.check_clock` from :mod:`rtloop.config.schema`), before anything is opened:
one line, exit 2.

A driver says what it needs of the config. :attr:`Driver.reports_si`: its device reports each
joint's position and velocity in SI units (rad, rad/s), so no ``[rig]`` sensor chain converts
them and its keys size nothing (a drive on a bus, a smart servo). :attr:`Driver.needs_plant`:
False when its device brings its own physics (a smart servo, a simulator of its own): the
config then has no ``[plant]`` and no ``[rig]``, its joints are the config's
``[joints.<name>]``, and no joint count is checked against a plant's.

A driver that loses its hardware raises :class:`rtloop.errors.DriverError` with a message that
says what was lost.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Protocol

from rtloop.errors import ExitCode, FaultError
from rtloop.settings.declare import Section, read_settings
from rtloop.system.launch import EmulatorProcess


@dataclass
class Sample:
    """One tick's measurements: joint positions (rad) and velocities (rad/s), the time (s) the
    hardware says they were taken, and the raw values behind them (codes, frames)."""

    time: float
    positions: list[float]
    velocities: list[float]
    raw: tuple = ()


def check_rails(codes: Sequence[int], maxdata: int, sensor: str) -> None:
    """A/D codes at a rail (0 or maxdata) are out of range, not measurements: a disconnected
    or broken wire, or a joint beyond what the sensor covers. Raises a SENSOR fault."""
    keys = "pot_gain, pot_range" if sensor == "potentiometer" else f"{sensor}_gain, " \
        f"{sensor}_range"
    for joint, code in enumerate(codes):
        if code <= 0 or code >= maxdata:
            raise FaultError(f"joint {joint + 1}: the {sensor} reads the A/D rail (code {code} "
                             f"of 0..{maxdata}): disconnected, or beyond its range (the rig's "
                             f"{keys} size it)", ExitCode.SENSOR)


class VoltageBounds(Protocol):
    """Per joint, the largest ``|V|`` the hardware can apply (a list, or :data:`NO_BOUND`)."""

    def __getitem__(self, joint: int) -> float: ...


class _NoBound:
    """``voltage_bounds()`` of a driver that knows no bound: inf for every joint."""

    def __getitem__(self, joint: int) -> float:
        return math.inf


NO_BOUND = _NoBound()


# Hosts of a socketcand server on this machine: the emulated drives' (only those are stepped).
LOOPBACK = ("127.0.0.1", "localhost", "::1")


class CanBusKeys:
    """What the keys of a python-can bus (``interface``, ``channel``, ``host``, ``port``: a
    bus drive's settings dataclass subclasses this) say of it."""

    interface: str
    channel: str
    bitrate: int | None
    host: str
    port: int

    @property
    def steppable(self) -> bool:
        """Only the emulated drives' paths can be stepped: python-can's ``virtual`` bus, or
        ``socketcand`` on this machine; any other interface (``socketcan``, ``pcan``,
        ``kvaser``, ...) or a remote socketcand is a real bus with real drives."""
        return self.interface == "virtual" or (self.interface == "socketcand"
                                               and self.host in LOOPBACK)

    def where(self, port: int) -> str:
        """The bus, for every message of its driver: ``socketcan can0``, ``socketcand can0 at
        127.0.0.1:29536`` (``port``: the server's, a spawned one's once it is known)."""
        where = f"{self.interface} {self.channel}"
        return where + (f" at {self.host}:{port}" if self.interface == "socketcand" else "")

    @property
    def link(self) -> str:
        """The bus as the config names it, for messages: ``the CAN bus socketcan can0``."""
        return f"the CAN bus {self.where(self.port)}"


class SpawnsDriveServer:
    """A bus driver whose config may spawn its emulated drives' server (``spawn_emulator``):
    :meth:`launch` starts it without waiting, :meth:`server_port` waits for its port. The
    driver's ``close`` stops ``server``."""

    server_module: ClassVar[str] = "emulator.drive_server"
    server_args: ClassVar[tuple[str, ...]] = ()  # before --port 0 --once --host HOST
    params: Any
    config: Any
    server: EmulatorProcess | None

    def launch(self) -> None:
        """With ``spawn_emulator``: start the emulated drives' server (open() waits for it)."""
        p = self.params
        if not p.spawn_emulator or self.server is not None:
            return
        self.server = EmulatorProcess(
            self.config.raw, module=self.server_module,
            args=[*self.server_args, "--port", "0", "--once", "--host", p.host],
            config_name=str(Path(self.config.file).resolve()), stop_grace=2.0,
            echo_stderr=True)
        try:
            self.server.spawn()
        except BaseException:
            self.server.stop()  # its directory
            self.server = None
            raise

    def server_port(self) -> int:
        """The port to connect to: the spawned server's, once it is ready, else the config's."""
        if not self.params.spawn_emulator:
            return int(self.params.port)
        self.launch()
        assert self.server is not None
        return int(self.server.wait_ready()["port"])


class Driver:
    """Base class of the backends, built-in or a plugin's (one module each, chosen by
    ``[driver] kind``, resolved by :data:`rtloop.settings.registry.DRIVERS`).

    A driver kind of one's own (an installed plugin in the entry-point group
    ``rtloop.drivers``, or ``kind = "package.module:Class"``) is a subclass that provides:

    - ``kind``: its name, the name of its table ``[driver.<kind>]``;
    - ``keys``: the frozen dataclass declaring that table's keys with
      :func:`rtloop.settings.declare.setting` (``rtloop settings`` prints it), or None;
      ``tables``: its sub-tables' declarations by name, if any;
    - ``parse(s) -> params`` (a classmethod): ``s`` is ``[driver.<kind>]``; the default reads
      ``keys`` from it (None without them) and rejects unknown keys;
    - ``__init__(params, config)``: the validated params and the whole validated config
      (:class:`rtloop.config.schema.Config`: ``run.period``, ``joints``, ...); nothing opened;
    - ``read()`` and ``write(voltages)`` (required), and where it applies ``open``,
      ``voltage_bounds``, ``safe_stop``, ``close``, ``counters``, ``steppable``: see each.

    ``rtloop.testing.check_driver`` runs the contract the built-ins pass on a kind. A parser or
    constructor that raises is a config error naming the key (exit 2); a ``read`` or ``write``
    that raises ends the run in a safe stop with exit 3.
    """

    kind: ClassVar[str] = "abstract"
    keys: ClassVar[type | None] = None
    tables: ClassVar[Mapping[str, type]] = {}
    required: ClassVar[tuple[str, ...]] = ("read", "write")  # what a kind must write itself
    #: True if the other end can be stepped (an emulator, an in-process plant); a real card's
    #: driver sets it False. Where it depends on the config, the parsed params say it (and the
    #: hardware's name for messages, ``link``): ``CanParams.steppable``. See
    #: drivers.registry.steppable.
    steppable: bool = True
    #: The command interfaces (:mod:`rtloop.settings.interfaces`) every joint of this backend's
    #: hardware accepts: a D/A card's, a VESC's are volts. A backend whose joints differ, or
    #: depend on its table, overrides :meth:`joint_interfaces`.
    command_interfaces: ClassVar[tuple[str, ...]] = ("voltage",)
    #: True if the device reports SI positions and velocities: the rig's sensor chain (its
    #: gains and A/D ranges, checked at load against the joints' limits) is not read. Where
    #: it depends on the config, the parsed params say it (``InProcessParams.reports_si``).
    reports_si: ClassVar[bool] = False
    #: False if the device brings its own physics: no ``[plant]`` (nor ``[rig]``) in its
    #: config; the joints are the config's.
    needs_plant: ClassVar[bool] = True

    @classmethod
    def joint_interfaces(cls, params: Any, joints: Sequence[str]) -> list[tuple[str, ...]]:
        """Per joint (``joints``: their names, in order), the command interfaces this backend
        with these parsed ``params`` accepts: checked at load against each joint's actuator."""
        return [cls.command_interfaces] * len(joints)

    @classmethod
    def parse(cls, s: Section) -> Any:
        """The validated params of ``[driver.<kind>]`` (``s``): ``keys`` read from it."""
        params = read_settings(cls.keys, s) if cls.keys is not None else None
        s.finish()
        return params

    @classmethod
    def interface_key(cls, joint: str) -> str:
        """The config key that decides what joint ``joint`` accepts (for the load's message
        when its actuator takes something else): the driver's kind, unless a backend's joint
        table decides it."""
        return "driver.kind"

    def launch(self) -> None:
        """Start, without waiting for it, what :meth:`open` needs beside this process (the
        emulator child of a run), so that its start-up overlaps the rest of the run's set-up
        (the session calls it first); :meth:`open` then waits for it, and :meth:`close` stops
        it, opened or not. Nothing by default; must not raise a DriverError that open() would
        not (a failure to start is open()'s to tell)."""

    def open(self) -> None:
        """Connect; raises DriverError if the hardware does not answer."""

    def read(self) -> Sample:  # pragma: no cover - interface
        raise NotImplementedError

    def write(self, voltages: Sequence[float]) -> None:  # pragma: no cover - interface
        """Each joint's command, in its actuator's unit (volts unless declared otherwise)."""
        raise NotImplementedError

    def voltage_bounds(self) -> VoltageBounds:
        """Per joint, the largest ``|V|`` (V) the hardware can apply now; after ``open()``, and
        each tick (a drive's V_in moves). ``inf``: this driver knows no bound (a test double).
        For a joint commanded in another interface, the largest command in its unit (``inf``
        when the hardware has none of its own)."""
        return NO_BOUND

    def bound_reasons(self) -> Sequence[str]:
        """Per joint, what sets ``voltage_bounds()`` (the keys that do), for the words that
        refuse a ``vmax`` above it; empty: the envelope's general words."""
        return ()

    def motor_voltage(self, joint: int, volts: float) -> float:
        """The voltage joint ``joint``'s motor gets when it is told ``volts`` (within the
        bound), as this driver's rig table says it: the D/A's code through the amplifier, its
        saturation and dead band; the log's ``voltage_applied``. By default ``volts``."""
        return volts

    def safe_stop(self) -> str | None:
        """Each joint's safe value (:mod:`rtloop.settings.interfaces`: 0 V, 0 A, 0 N m,
        0 rad/s, or the present position held); must not raise. A driver that can tell
        whether the hardware took it returns one line saying so (logged as a ``safe_stop``
        event)."""
        return None

    def counters(self) -> dict[str, int]:
        """What this driver counted during the run that its user should see (the summary's
        ``driver`` map and its line at the end of a run); none by default."""
        return {}

    def close(self) -> None:
        """Release the link (after safe_stop)."""

    def __enter__(self) -> Driver:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self.safe_stop()
        finally:
            self.close()
