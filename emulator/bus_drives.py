"""What the emulated drives on a python-can bus share, whatever protocol they speak (the VESCs of
:mod:`emulator.can_drive`, the CiA 402 drives of :mod:`emulator.cia402_drive`, the ODrive axes of
:mod:`emulator.odrive`): the rig (one bus, one plant, one drive per joint), the drive time in
fixed physics steps, a frame sent and the frames waiting taken, the realtime serving loop.

Nothing here reads or builds a frame's payload: each drive's protocol stays in its own module
(the emulator speaks only the hardware's protocol). A subclass says how its drives turn one
physics step into the motors' voltages (:meth:`BusDrives._control`), what follows the step
(:meth:`BusDrives._stepped`: the measurements, the frames then due), what a frame does
(:meth:`BusDrives.handle`) and what runs on the wall clock (:meth:`BusDrives.service`).

Time is the drive's own (``time``, s, ``steps`` physics steps of ``h``). Realtime: the wall clock
moves it (:meth:`BusDrives.advance_to` from :meth:`BusDrives.run`); lockstep (``period`` given):
the protocol's own event (every drive commanded, a SYNC) runs one control period,
:meth:`BusDrives._step_period`.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # python-can itself only where frames are sent: not for a daq run's config
    import can

    from emulator.plant import Plant
    from rtloop.settings.declare import Section

CATCH_UP = 0.01  # s of physics between two frames at most (realtime)
MAX_LAG = 0.05  # s the drive time may fall behind the wall clock before it slips


def check_joint_tables(js: Section, joints: Sequence[str], ids: Sequence[int],
                       same_id: str) -> None:
    """The drives' ``joints`` tables ``js`` read, one a joint, their bus ids ``ids``: a table
    of no joint, or two drives on one id (``same_id`` says so), is the error naming it."""
    extra = [n for n in js.data if n not in joints]
    if extra:
        raise js.error(extra[0], f"no such joint (the joints are {', '.join(joints)})")
    if len(set(ids)) != len(ids):
        raise js.error("", f"{same_id} ({list(ids)})")


class BusDrives:
    """The ``count`` drives (one per joint of ``plant``; ``noun`` names them in the error) on
    ``bus``, stepping the plant every ``physics_step`` s; ``period`` set: lockstep, ``None``:
    realtime. Frames go out with extended (29-bit) ids if ``extended_id``, else standard ones.

    A subclass sets ``stats`` (with at least ``frames_out``, ``send_errors`` and, for
    :meth:`run`, ``slips``) and then calls :meth:`_restart`. Raises ValueError when ``count``
    is not the plant's number of joints."""

    stats: dict[str, int]

    def __init__(self, bus: can.BusABC, plant: Plant, count: int, noun: str,
                 physics_step: float, period: float | None, extended_id: bool) -> None:
        import can

        if count != plant.dof:
            raise ValueError(f"{count} {noun} for a plant of {plant.dof} joints")
        self._message, self._send_errors = can.Message, (can.CanError, OSError)
        self._extended_id = extended_id
        self.bus = bus
        self.plant = plant
        self.h = physics_step
        self.period = period
        self.substeps = round(period / physics_step) if period is not None else 0
        self.wall_clock: Callable[[], float] = time.monotonic  # injectable, for tests
        self.time = 0.0
        self.steps = 0  # physics steps done
        self.voltages = [0.0] * plant.dof  # the armature voltages of the last physics step
        self._t0 = 0.0  # realtime: the wall clock at drive time 0

    @property
    def lockstep(self) -> bool:
        return self.period is not None

    def _restart(self) -> None:
        """The rig from rest: the plant's initial state, drive time 0 (a subclass then boots
        its drives)."""
        self.plant.reset()
        self.time = 0.0
        self.steps = 0
        self.voltages = [0.0] * self.plant.dof
        self._t0 = self.wall_clock()

    # ------------------------------------------------------------------ frames in

    def handle(self, msg: can.Message) -> None:
        """Take one frame off the bus at the drives' current time; never raises."""
        raise NotImplementedError

    # ------------------------------------------------------------------ time

    def advance_to(self, t: float) -> None:
        """Realtime: integrate up to drive time ``t`` in physics steps."""
        while self.time + self.h <= t + 1e-12:
            self._physics_step()

    def _step_period(self) -> None:
        """Lockstep: one control period of physics steps."""
        for _ in range(self.substeps):
            self._physics_step()

    def _physics_step(self) -> None:
        h = self.h
        self._control(h)
        self.plant.step(self.voltages, h)
        self.steps += 1
        self.time = self.steps * h
        self._stepped(h)

    def _control(self, h: float) -> None:
        """Each drive's armature voltage of the physics step of ``h`` into ``voltages``."""
        raise NotImplementedError

    def _stepped(self, h: float) -> None:
        """After a physics step of ``h``: what the drives measure, the frames then due."""

    def service(self) -> None:
        """What runs on the wall clock, between frames (heartbeats, watchdogs)."""

    # ------------------------------------------------------------------ frames out

    def _send(self, arbitration_id: int, data: bytes) -> None:
        try:
            self.bus.send(self._message(arbitration_id=arbitration_id, data=data,
                                        is_extended_id=self._extended_id))
            self.stats["frames_out"] += 1
        except self._send_errors:
            self.stats["send_errors"] += 1

    # ------------------------------------------------------------------ running

    def receive(self, timeout: float = 0.0) -> int:
        """Handle every frame waiting on the bus (the first within ``timeout``); how many."""
        n = 0
        msg = self.bus.recv(timeout)
        while msg is not None:
            self.handle(msg)
            n += 1
            msg = self.bus.recv(0.0)
        return n

    def run(self, stop: threading.Event, clock: Callable[[], float] = time.monotonic) -> None:
        """Serve until ``stop`` is set: lockstep, the frames drive time; realtime, the wall
        clock. :meth:`service` after each frame or 1 ms without one.

        Realtime on a machine too busy to keep up: the plant catches up at most
        ``CATCH_UP`` s between two frames (the frames are answered in time), and a drive time
        more than ``MAX_LAG`` s behind the wall clock slips to it (counted in ``slips``)."""
        self.wall_clock = clock
        self._t0 = clock()
        while not stop.is_set():
            msg = self.bus.recv(0.001)
            if not self.lockstep:
                now = clock() - self._t0
                if now - self.time > MAX_LAG:
                    self._t0 += now - self.time - self.h
                    self.stats["slips"] += 1
                    now = clock() - self._t0
                self.advance_to(min(now, self.time + CATCH_UP))
            if msg is not None:
                self.handle(msg)
            self.service()
