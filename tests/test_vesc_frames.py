"""The VESC frames of rtloop/wire/vesc.py against the firmware's layouts (vedderb/bldc comm_can.c:
``buffer_append_int32/int16`` of ``(intN_t)(value * scale)``, big-endian) and, independently,
against cantools decoding the shipped rtloop/wire/vesc.dbc."""

from __future__ import annotations

import math
import struct
import subprocess
import sys
from pathlib import Path

import cantools
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rtloop.wire import vesc

DBC = Path(__file__).resolve().parents[1] / "rtloop" / "wire" / "vesc.dbc"


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(DBC))


def test_ids_are_packet_shifted_by_eight_or_controller_id():
    assert vesc.frame_id(vesc.SET_DUTY, 1) == 0x001
    assert vesc.frame_id(vesc.SET_CURRENT, 1) == 0x101
    assert vesc.frame_id(vesc.STATUS, 1) == 0x901
    assert vesc.frame_id(vesc.STATUS_4, 1) == 0x1001
    assert vesc.frame_id(vesc.PING, 1) == 0x1101
    assert vesc.frame_id(vesc.PONG, 254) == 0x12FE
    assert vesc.frame_id(vesc.STATUS_5, 42) == 0x1B2A
    assert vesc.split_id(0x1B2A) == (vesc.STATUS_5, 42)
    # The packet numbers of datatypes.h's CAN_PACKET_ID.
    assert (vesc.SET_DUTY, vesc.SET_CURRENT, vesc.STATUS, vesc.STATUS_4, vesc.PING, vesc.PONG,
            vesc.STATUS_5) == (0, 1, 9, 16, 17, 18, 27)


def test_payloads_byte_for_byte_as_the_firmware_writes_them():
    # SET_DUTY: int32(duty * 1e5), truncated toward zero
    assert vesc.encode_set_duty(0.5) == bytes.fromhex("0000C350")
    assert vesc.encode_set_duty(-0.123456) == struct.pack(">i", -12345)
    assert vesc.encode_set_current(-2.5) == struct.pack(">i", -2500)
    # STATUS: int32 ERPM, int16 current * 10, int16 duty * 1000
    assert vesc.encode_status(-1500.9, 12.34, 0.9519) == bytes.fromhex("FFFFFA24007B03B7")
    # STATUS_4: T_fet * 10, T_motor * 10, I_in * 10, pid_pos * 50 (30.05 * 10 = 300.4999...)
    assert vesc.encode_status_4(25.0, 30.05, -2.5, 359.99) == bytes.fromhex("00FA012CFFE7464F")
    # STATUS_5: int32 tachometer, int16 V_in * 10, int16 0
    assert vesc.encode_status_5(-7, 24.0) == bytes.fromhex("FFFFFFF900F00000")
    assert vesc.encode_ping(254) == b"\xfe"
    assert vesc.encode_pong(1) == b"\x01\x00"


def test_decoding_the_firmware_bytes():
    assert vesc.decode_set_duty(bytes.fromhex("FFFF3CB0")) == pytest.approx(-0.5)
    s = vesc.decode_status(bytes.fromhex("FFFFFA24007B03B7"))
    assert (s.erpm, s.current, s.duty) == (-1500.0, 12.3, 0.951)
    s4 = vesc.decode_status_4(bytes.fromhex("00FA012CFFE7464F"))
    assert (s4.temp_fet, s4.temp_motor, s4.current_in, s4.pid_pos) == (25.0, 30.0, -2.5, 359.98)
    s5 = vesc.decode_status_5(bytes.fromhex("FFFFFFF900F00000"))
    assert (s5.tachometer, s5.v_in) == (-7, 24.0)
    assert vesc.decode_ping(b"\x05") == 5
    assert vesc.decode_pong(b"\x03\x00") == (3, vesc.HW_TYPE_VESC)
    assert vesc.decode_set_current(bytes.fromhex("FFFFF63C") + b"\x00\x10") == -2.5  # 6 bytes


def test_truncation_toward_zero_and_saturation():
    assert vesc.to_int(2.99, 1.0) == 2
    assert vesc.to_int(-2.99, 1.0) == -2
    assert vesc.to_int(1e12, 1.0) == 2**31 - 1
    assert vesc.to_int(-5000.0, 10.0, 16) == -(2**15)
    assert vesc.to_int(float("nan"), 1e5) == 0
    assert vesc.encode_set_duty(float("inf")) == struct.pack(">i", 2**31 - 1)


@pytest.mark.parametrize("decode, length", [
    (vesc.decode_set_duty, 4), (vesc.decode_status, 8), (vesc.decode_status_4, 8),
    (vesc.decode_status_5, 8), (vesc.decode_ping, 1)])
def test_wrong_lengths_are_frame_errors(decode, length):
    for n in (0, length - 1, length + 1):
        with pytest.raises(vesc.FrameError):
            decode(bytes(n))
    decode(bytes(length))
    with pytest.raises(vesc.FrameError):
        vesc.decode_set_current(bytes(5))
    with pytest.raises(vesc.FrameError):
        vesc.decode_pong(bytes(3))


duty = st.floats(-1.0, 1.0)
erpm = st.floats(-2e9, 2e9)
current = st.floats(-3000.0, 3000.0)
angle = st.floats(0.0, 359.99)
temperature = st.floats(-40.0, 150.0)
v_in = st.floats(0.0, 3000.0)


@given(duty, erpm, current, angle, temperature, v_in, st.integers(-(2**31), 2**31 - 1))
def test_round_trip_within_one_step_truncating_toward_zero(d, rpm, i, pos, temp, v, tacho):
    def close(decoded, value, step):
        assert abs(decoded - value) < step * (1 + 1e-9) + 1e-9
        assert abs(decoded) <= abs(value) + 1e-9  # truncation, never away from zero

    close(vesc.decode_set_duty(vesc.encode_set_duty(d)), d, 1e-5)
    close(vesc.decode_set_current(vesc.encode_set_current(i)), i, 1e-3)
    s = vesc.decode_status(vesc.encode_status(rpm, i, d))
    close(s.erpm, rpm, 1.0)
    close(s.current, i, 0.1)
    close(s.duty, d, 1e-3)
    s4 = vesc.decode_status_4(vesc.encode_status_4(temp, temp, i, pos))
    close(s4.temp_fet, temp, 0.1)
    close(s4.current_in, i, 0.1)
    close(s4.pid_pos, pos, 0.02)
    s5 = vesc.decode_status_5(vesc.encode_status_5(tacho, v))
    assert s5.tachometer == tacho
    close(s5.v_in, v, 0.1)


def test_the_dbc_describes_the_same_frames(db):
    expected = {
        "VESC_SET_DUTY_1": (vesc.frame_id(vesc.SET_DUTY, 1), 4),
        "VESC_SET_CURRENT_1": (vesc.frame_id(vesc.SET_CURRENT, 1), 4),
        "VESC_STATUS_1": (vesc.frame_id(vesc.STATUS, 1), 8),
        "VESC_STATUS_4_1": (vesc.frame_id(vesc.STATUS_4, 1), 8),
        "VESC_PING_1": (vesc.frame_id(vesc.PING, 1), 1),
        "VESC_PONG_254": (vesc.frame_id(vesc.PONG, 254), 2),
        "VESC_STATUS_5_1": (vesc.frame_id(vesc.STATUS_5, 1), 8),
    }
    assert {m.name for m in db.messages} == set(expected)
    for name, (frame_id, length) in expected.items():
        m = db.get_message_by_name(name)
        assert (m.frame_id, m.length, m.is_extended_frame) == (frame_id, length, True)


def _dbc(db, packet, controller_id, data):
    return db.decode_message(vesc.frame_id(packet, controller_id), data, force_extended_id=True)


@given(duty, erpm, current, angle, temperature, v_in, st.integers(-(2**31), 2**31 - 1))
def test_cantools_reads_our_frames_within_one_step(db, d, rpm, i, pos, temp, v, tacho):
    def close(physical, value, step):
        assert abs(physical - value) < step * (1 + 1e-9) + 1e-9

    close(_dbc(db, vesc.SET_DUTY, 1, vesc.encode_set_duty(d))["duty"], d, 1e-5)
    close(_dbc(db, vesc.SET_CURRENT, 1, vesc.encode_set_current(i))["current"], i, 1e-3)
    s = _dbc(db, vesc.STATUS, 1, vesc.encode_status(rpm, i, d))
    close(s["erpm"], rpm, 1.0)
    close(s["current"], i, 0.1)
    close(s["duty"], d, 1e-3)
    s4 = _dbc(db, vesc.STATUS_4, 1, vesc.encode_status_4(temp, temp, i, pos))
    close(s4["temp_fet"], temp, 0.1)
    close(s4["temp_motor"], temp, 0.1)
    close(s4["current_in"], i, 0.1)
    close(s4["pid_pos"], pos, 0.02)
    s5 = _dbc(db, vesc.STATUS_5, 1, vesc.encode_status_5(tacho, v))
    assert s5["tachometer"] == tacho
    close(s5["v_in"], v, 0.1)
    assert s5["reserved"] == 0


@given(duty, st.floats(-2e6, 2e6), st.floats(-3000.0, 3000.0), angle, v_in)
def test_frames_cantools_encodes_decode_here_within_one_step(db, d, rpm, i, pos, v):
    # cantools rounds to the nearest step where the firmware truncates: one step apart at most.
    def close(decoded, value, step):
        assert abs(decoded - value) <= step * 0.5 * (1 + 1e-6) + 1e-9

    data = db.encode_message("VESC_SET_DUTY_1", {"duty": d}, strict=False)
    close(vesc.decode_set_duty(data), d, 1e-5)
    data = db.encode_message("VESC_STATUS_1", {"erpm": rpm, "current": i, "duty": d},
                             strict=False)
    s = vesc.decode_status(data)
    close(s.erpm, rpm, 1.0)
    close(s.current, i, 0.1)
    close(s.duty, d, 1e-3)
    data = db.encode_message("VESC_STATUS_4_1", {"temp_fet": 25.0, "temp_motor": 30.0,
                                                 "current_in": i, "pid_pos": pos}, strict=False)
    close(vesc.decode_status_4(data).pid_pos, pos, 0.02)
    data = db.encode_message("VESC_STATUS_5_1", {"tachometer": 12, "v_in": v, "reserved": 0},
                             strict=False)
    close(vesc.decode_status_5(data).v_in, v, 0.1)
    data = db.encode_message("VESC_PONG_254", {"controller_id": 1, "hw_type": 0})
    assert vesc.decode_pong(data) == (1, 0)


def test_mounting_conversions_by_hand():
    m = vesc.Mounting(controller_id=1, gear_ratio=120.0, sign=1, pole_pairs=7)
    # 1 rad/s at the joint = 120 rad/s at the motor = 1145.9 RPM = 8021.4 ERPM with 7 pole pairs
    assert m.erpm(1.0) == pytest.approx(120.0 * 60.0 / (2 * math.pi) * 7)
    assert m.joint_velocity(m.erpm(0.37)) == pytest.approx(0.37)
    # 0.1 rad at the joint = 12 rad = 687.55 motor degrees
    assert m.motor_angle(0.1) == pytest.approx(12.0)
    assert m.tacho_step == pytest.approx(60.0 / 7)  # 6 counts per electrical revolution
    assert m.counts_per_joint_turn == 6 * 7 * 120
    assert m.joint_position(math.degrees(12.0)) == pytest.approx(0.1)
    r = vesc.Mounting(controller_id=2, gear_ratio=10.0, sign=-1, pole_pairs=1)
    assert r.erpm(1.0) == pytest.approx(-10.0 * 60.0 / (2 * math.pi))
    assert r.motor_angle(0.01) == pytest.approx(-0.1)
    assert r.joint_position(-math.degrees(0.1)) == pytest.approx(0.01)


# ---------------------------------------------------------------------------- the DBC generator


def test_the_shipped_dbc_is_the_generated_one_for_id_1():
    from rtloop.wire.vesc_dbc import dbc_text

    assert DBC.read_text() == dbc_text([1], 254)


def test_rtloop_dbc_writes_the_dbc_of_other_ids(tmp_path):
    from rtloop.tools.cli import main

    out = tmp_path / "two.dbc"
    assert main(["dbc", "--id", "2", "--id", "3", "--host-id", "200", "--out", str(out)]) == 0
    db = cantools.database.load_file(str(out))
    for cid in (2, 3):
        m = db.get_message_by_name(f"VESC_SET_DUTY_{cid}")
        assert (m.frame_id, m.is_extended_frame) == (vesc.frame_id(vesc.SET_DUTY, cid), True)
        decoded = db.decode_message(vesc.frame_id(vesc.STATUS_5, cid),
                                    vesc.encode_status_5(-12, 24.0), force_extended_id=True)
        assert decoded["tachometer"] == -12 and decoded["v_in"] == pytest.approx(24.0)
    assert db.get_message_by_name("VESC_PONG_200").frame_id == vesc.frame_id(vesc.PONG, 200)
    erpm = db.get_message_by_name("VESC_STATUS_2").get_signal_by_name("erpm")  # drive 2
    assert erpm.unit == "erpm" and "pole pairs" in erpm.comment  # electrical, not shaft RPM
    assert main(["dbc", "--id", "200", "--host-id", "200", "--out", str(out)]) == 2
    with pytest.raises(SystemExit) as refused:  # argparse: the option's bounds
        main(["dbc", "--id", "255", "--out", str(out)])
    assert refused.value.code == 2


def _candump_line(packet: int, controller_id: int, data: bytes) -> str:
    """A line as ``candump can0`` prints an extended frame."""
    return (f"  can0  {vesc.frame_id(packet, controller_id):08X}   [{len(data)}]  "
            + " ".join(f"{b:02X}" for b in data))


def test_the_docs_cantools_decode_call_decodes_set_duty(tmp_path):
    from rtloop.wire.vesc_dbc import SED_MARK_EXTENDED

    page = (Path(__file__).resolve().parents[1] / "docs" / "how-to" / "vesc.md").read_text()
    assert f"candump can0 | {SED_MARK_EXTENDED} | cantools decode rtloop/wire/vesc.dbc" in page
    dump = tmp_path / "candump.txt"
    dump.write_text("\n".join([
        _candump_line(vesc.SET_DUTY, 1, vesc.encode_set_duty(0.25)),
        _candump_line(vesc.SET_CURRENT, 1, vesc.encode_set_current(-1.5)),
        _candump_line(vesc.STATUS, 1, vesc.encode_status(1234.0, 2.5, 0.25)),
        _candump_line(vesc.STATUS_5, 1, vesc.encode_status_5(77, 24.0)),
        _candump_line(vesc.PONG, 254, vesc.encode_pong(1)),
    ]) + "\n")
    cantools_cli = f"{sys.executable} -m cantools"
    done = subprocess.run(["bash", "-c", f"{SED_MARK_EXTENDED} < {dump} | {cantools_cli} decode "
                          f"-s {DBC}"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert "VESC_SET_DUTY_1(duty: 0.25)" in lines[0]
    assert "VESC_SET_CURRENT_1(current: -1.5 A)" in lines[1]
    assert "VESC_STATUS_1(erpm: 1234 erpm" in lines[2]
    assert "tachometer: 77 steps" in lines[3] and "VESC_PONG_254(controller_id: 1" in lines[4]
    assert "Unknown" not in done.stdout
