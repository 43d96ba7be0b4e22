"""The emulated VESC drive (emulator/can_drive.py) on python-can's virtual bus, its time moved by
the test (advance_to) or by commands (lockstep): duty to volts, the clamp and the minimum duty,
the command timeout, status frames, PING/PONG, SET_CURRENT, and frames it must ignore."""

from __future__ import annotations

import itertools
import math

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from emulator.can_drive import CanDriveEmulator, DriveParams
from emulator.plant import ArmParams, IdentifiedParams, make_plant, parse_arm
from rtloop.settings.declare import Section
from rtloop.wire import vesc

H = 0.0005
_channels = itertools.count()
ONE = vesc.Mounting(1, 120.0)


def frame(packet: int, controller_id: int, data: bytes, **kw) -> can.Message:
    return can.Message(arbitration_id=vesc.frame_id(packet, controller_id), data=data,
                       is_extended_id=True, **kw)


def arm_params(links: int) -> ArmParams:
    return parse_arm(Section({"links": links}, "test"))


class Rig:
    """A drive emulator and a test node on one fresh virtual bus."""

    def __init__(self, mounts=(ONE,), period=None, plant=None, **params):
        # Status as can_step.toml enables it (a stock drive sends none: test_vesc_firmware.py).
        params = {"status_msgs_r1": vesc.NEEDED_STATUS_MSGS, "status_rate_1_hz": 200, **params}
        channel = f"test-drive-{next(_channels)}"
        self.drive_bus = can.Bus(interface="virtual", channel=channel)
        self.bus = can.Bus(interface="virtual", channel=channel)
        plant = plant or make_plant("identified", IdentifiedParams(), H)
        self.emu = CanDriveEmulator(self.drive_bus, plant, list(mounts), DriveParams(**params),
                                    H, period)
        self.boot = self.frames()  # the status set a drive sends at power-on (time 0)

    def send(self, msg: can.Message) -> None:
        self.bus.send(msg)
        self.emu.receive()

    def frames(self) -> list[can.Message]:
        out = []
        msg = self.bus.recv(0.0)
        while msg is not None:
            out.append(msg)
            msg = self.bus.recv(0.0)
        return out

    def close(self) -> None:
        self.drive_bus.shutdown()
        self.bus.shutdown()


@pytest.fixture
def rig():
    rigs = []

    def make(**kw) -> Rig:
        rigs.append(Rig(**kw))
        return rigs[-1]

    yield make
    for r in rigs:
        r.close()


def statuses(frames, packet, decode):
    return [decode(m.data) for m in frames if vesc.split_id(m.arbitration_id)[0] == packet]


def test_duty_becomes_duty_times_v_in_clamped_with_a_minimum(rig):
    r = rig(v_in=24.0)
    for duty, volts in ((0.5, 12.0), (-0.25, -6.0), (1.5, 0.95 * 24.0), (-2.0, -0.95 * 24.0),
                        (0.004, 0.0), (-0.004, 0.0), (0.005, 0.12)):
        r.send(frame(vesc.SET_DUTY, 1, vesc.encode_set_duty(duty)))
        r.emu.advance_to(r.emu.time + 0.001)
        assert r.emu.applied_voltages()[0] == pytest.approx(volts)
    # The STATUS duty is the applied one, after the clamp.
    r.send(frame(vesc.SET_DUTY, 1, vesc.encode_set_duty(1.5)))
    r.frames()
    r.emu.advance_to(r.emu.time + 0.01)
    assert statuses(r.frames(), vesc.STATUS, vesc.decode_status)[-1].duty == 0.95


def test_sign_reverses_the_motor_on_the_plant(rig):
    r = rig(mounts=(vesc.Mounting(1, 120.0, sign=-1),))
    r.send(frame(vesc.SET_DUTY, 1, vesc.encode_set_duty(0.5)))
    r.emu.advance_to(0.2)
    assert r.emu.applied_voltages() == [-12.0]
    assert r.emu.plant.positions[0] < 0.0
    last = statuses(r.frames(), vesc.STATUS, vesc.decode_status)[-1]
    assert last.erpm > 0.0 and last.duty == 0.5  # the motor turns forward, the joint backward


def test_the_command_timeout_releases_the_motor_and_the_next_command_resumes(rig):
    r = rig(timeout_ms=100.0, status_rate_1_hz=1000)
    r.send(frame(vesc.SET_DUTY, 1, vesc.encode_set_duty(0.5)))
    r.emu.advance_to(0.1)  # exactly the timeout: still driven
    assert r.emu.applied_voltages() == [12.0]
    assert statuses(r.frames(), vesc.STATUS, vesc.decode_status)[-1].duty == 0.5
    r.emu.advance_to(0.1 + H)  # the step that starts at the timeout is still driven
    assert r.emu.applied_voltages() == [12.0]
    r.emu.advance_to(0.1 + 2 * H)  # the first step that starts past it: released
    assert r.emu.applied_voltages() == [0.0]
    assert r.emu.stats["timeouts"] == 1
    r.emu.advance_to(0.5)
    assert r.emu.applied_voltages() == [0.0]
    assert statuses(r.frames(), vesc.STATUS, vesc.decode_status)[-1].duty == 0.0
    assert r.emu.stats["timeouts"] == 1  # released once, stays released
    r.send(frame(vesc.SET_DUTY, 1, vesc.encode_set_duty(-0.25)))
    r.emu.advance_to(0.55)
    assert r.emu.applied_voltages() == [-6.0]
    # Commands that keep coming keep the motor driven past any number of timeouts.
    for k in range(1, 30):
        r.send(frame(vesc.SET_DUTY, 1, vesc.encode_set_duty(0.25)))
        r.emu.advance_to(0.55 + 0.05 * k)
    assert r.emu.applied_voltages() == [6.0]
    assert r.emu.stats["timeouts"] == 1


def test_status_frames_at_the_status_rate_carry_the_plant_state(rig):
    r = rig(status_rate_1_hz=100, v_in=24.0)
    r.send(frame(vesc.SET_DUTY, 1, vesc.encode_set_duty(0.5)))
    r.emu.advance_to(0.99)  # status sets at t = 0 (boot), 0.01, ..., 0.99
    frames = r.boot + r.frames()
    ids = [m.arbitration_id for m in frames]
    assert ids == [vesc.frame_id(p, 1) for p in (vesc.STATUS, vesc.STATUS_4, vesc.STATUS_5)] * 100
    mount = vesc.Mounting(1, 120.0)
    q, qd = r.emu.plant.positions[0], r.emu.plant.velocities[0]
    s = statuses(frames, vesc.STATUS, vesc.decode_status)[-1]
    s4 = statuses(frames, vesc.STATUS_4, vesc.decode_status_4)[-1]
    s5 = statuses(frames, vesc.STATUS_5, vesc.decode_status_5)[-1]
    assert s.erpm == int(mount.erpm(qd))
    # Sensorless, 1 pole pair: pid_pos is the electrical phase = the motor angle here; the
    # tachometer counts 60-degree steps of it from boot, where it read 3 (the step of phase 0).
    motor_deg = math.degrees(120.0 * q)
    assert s4.pid_pos == pytest.approx(motor_deg % 360.0, abs=0.02)
    assert s5.tachometer == math.floor((motor_deg + 180.0) / 60.0) and s5.tachometer > 6
    assert s5.v_in == 24.0 and s4.temp_fet == 25.0


def test_ping_gets_a_pong_addressed_to_the_sender(rig):
    r = rig()
    r.send(frame(vesc.PING, 1, vesc.encode_ping(254)))
    (pong,) = r.frames()  # realtime: the PONG alone
    assert pong.arbitration_id == vesc.frame_id(vesc.PONG, 254) and pong.is_extended_id
    assert vesc.decode_pong(pong.data) == (1, vesc.HW_TYPE_VESC)
    r.send(frame(vesc.PING, 2, vesc.encode_ping(254)))  # another drive's PING: no answer
    assert r.frames() == []


def test_broadcast_commands_reach_every_drive(rig):
    plant = make_plant("arm", arm_params(2), H)
    r = rig(mounts=(vesc.Mounting(3), vesc.Mounting(4)), plant=plant)
    r.send(frame(vesc.SET_DUTY, vesc.BROADCAST_ID, vesc.encode_set_duty(0.1)))
    r.emu.advance_to(0.01)
    assert r.emu.applied_voltages() == [pytest.approx(2.4), pytest.approx(2.4)]


def test_lockstep_steps_one_period_when_every_drive_has_its_command(rig):
    plant = make_plant("arm", arm_params(2), H)
    r = rig(mounts=(vesc.Mounting(1), vesc.Mounting(2)), plant=plant, period=0.005)
    r.send(frame(vesc.PING, 1, vesc.encode_ping(254)))
    assert [vesc.split_id(m.arbitration_id) for m in r.frames()] == [(vesc.PONG, 254)]
    r.send(frame(vesc.SET_DUTY, 1, vesc.encode_set_duty(0.2)))
    assert r.emu.steps == 0 and r.frames() == []  # waits for drive 2
    r.send(frame(vesc.SET_DUTY, 2, vesc.encode_set_duty(-0.2)))
    assert r.emu.steps == 10 and r.emu.time == pytest.approx(0.005)
    assert [vesc.split_id(m.arbitration_id) for m in r.frames()] == [
        (p, i) for i in (1, 2) for p in (vesc.STATUS, vesc.STATUS_4, vesc.STATUS_5)]
    assert r.emu.applied_voltages() == [pytest.approx(4.8), pytest.approx(-4.8)]
    for _ in range(3):
        r.send(frame(vesc.SET_DUTY, 1, vesc.encode_set_duty(0.2)))
        r.send(frame(vesc.SET_DUTY, 2, vesc.encode_set_duty(-0.2)))
    assert r.emu.steps == 40
    assert len(r.frames()) == 18


def test_set_current_regulates_the_arm_motor_current(rig):
    plant = make_plant("arm", arm_params(1), H)
    r = rig(plant=plant)
    r.send(frame(vesc.SET_CURRENT, 1, vesc.encode_set_current(0.8)))
    r.emu.advance_to(0.05)
    # An integrating loop lags the back-EMF of the accelerating motor a little.
    assert plant.currents[0] == pytest.approx(0.8, abs=0.04)
    assert r.emu.applied_voltages()[0] > 0.0
    r.send(frame(vesc.SET_CURRENT, 1, vesc.encode_set_current(-0.3)))
    r.emu.advance_to(0.06)
    assert plant.currents[0] == pytest.approx(-0.3, abs=0.04)


def test_set_current_on_a_plant_without_a_current_releases_the_motor(rig):
    r = rig()
    r.send(frame(vesc.SET_DUTY, 1, vesc.encode_set_duty(0.5)))
    r.send(frame(vesc.SET_CURRENT, 1, vesc.encode_set_current(1.0)))
    r.emu.advance_to(0.01)
    assert r.emu.applied_voltages() == [0.0]
    assert r.emu.stats["unsupported"] == 1


def test_foreign_unknown_and_malformed_frames_are_ignored_and_counted(rig):
    r = rig()
    r.send(frame(vesc.SET_DUTY, 1, vesc.encode_set_duty(0.5)))
    junk = [
        can.Message(arbitration_id=0x001, data=vesc.encode_set_duty(-0.9), is_extended_id=False),
        frame(vesc.SET_DUTY, 7, vesc.encode_set_duty(-0.9)),  # another drive's command
        frame(vesc.STATUS, 2, bytes(8)),  # another drive's status
        frame(3, 1, bytes(4)),  # SET_RPM: not handled here
        frame(0x1FFFF, 1, bytes(8)),  # no such packet
        frame(vesc.SET_DUTY, 1, b"\x00\x01\x02"),  # too short
        frame(vesc.SET_DUTY, 1, bytes(8)),  # too long
        frame(vesc.SET_CURRENT, 1, bytes(5)),
        frame(vesc.PING, 1, b""),
        frame(vesc.SET_DUTY, 1, bytes(4), is_error_frame=True),
        frame(vesc.SET_DUTY, 1, b"", is_remote_frame=True),
    ]
    for msg in junk:
        r.send(msg)
    stats = r.emu.stats
    assert (stats["foreign"], stats["unknown"], stats["malformed"]) == (5, 2, 4)
    assert stats["commands"] == 1 and stats["frames_in"] == 1 + len(junk)
    r.emu.advance_to(0.01)
    assert r.emu.applied_voltages() == [12.0]  # still the one good command
    assert not any(vesc.split_id(m.arbitration_id)[0] == vesc.PONG for m in r.frames())


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 0x1FFFFFFF), st.binary(max_size=8), st.booleans())
def test_no_frame_makes_the_drive_raise(arbitration_id, data, extended):
    r = Rig()
    try:
        if not extended:
            arbitration_id &= 0x7FF
        r.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=extended))
        r.emu.advance_to(0.002)
        assert r.emu.stats["frames_in"] == 1
    finally:
        r.close()
