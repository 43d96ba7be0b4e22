"""The emulated PCL-818L-style card behaves like the card: A/D codes and rails, the 10 Hz filter,
the D/A + amplifier's saturation, the enable and its watchdog, noise levels, faults."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from emulator.daq_card import (
    AI_RANGES,
    CardError,
    DaqCard,
    parse_card,
)
from emulator.output import OutputParams, OutputStage
from emulator.plant import IdentifiedParams, IdentifiedPlant
from emulator.sensors import Adc, SensorParams
from rtloop.errors import ConfigError
from rtloop.settings.declare import Section
from rtloop.settings.rig import parse_rig
from rtloop.wire.daq import (
    SUBDEV_AI,
    SUBDEV_AO,
    SUBDEV_DI,
    SUBDEV_DO,
    comedi_from_phys,
    comedi_to_phys,
    dac_code,
)

H = 0.0005  # the configs' physics step


def make_card(sensors: SensorParams | None = None, rig: dict | None = None,
              **card: object) -> DaqCard:
    """A one-joint card: ``rig`` is a [rig] table, ``card`` the [emulator.card] keys."""
    rig_settings = parse_rig(Section(dict(rig or {}), "test.toml", "rig"), ["joint1"])
    params = parse_card(Section(dict(card), "test.toml", "emulator.card"), rig_settings)
    plant = IdentifiedPlant(IdentifiedParams(gravity_voltage=0.0), H)  # rests at 0 V
    return DaqCard(params, sensors or SensorParams(), plant, H, 10, seed=7)


QUIET = SensorParams(pot_noise=0.0, tacho_noise=0.0, filter_hz=0.0)


def test_comedi_conversions_agree_to_the_bit_for_every_code_of_every_range():
    for lo, hi in AI_RANGES:
        adc = Adc(12, hi)
        for raw in range(1, 4095):
            phys = comedi_to_phys(raw, lo, hi, 4095)
            assert adc.to_phys(raw) == phys
            assert adc.to_raw(phys) == raw == comedi_from_phys(phys, lo, hi, 4095)
        # the rails are out of range: NaN, as comedilib's COMEDI_OOR_NAN reads them
        assert math.isnan(adc.to_phys(0)) and math.isnan(adc.to_phys(4095))


@pytest.mark.parametrize("gain_code", range(4))
def test_a_d_steps_one_lsb_of_the_chosen_range_and_clips_at_the_rails(gain_code):
    card = make_card(QUIET)
    lo, hi = AI_RANGES[gain_code]
    lsb = (hi - lo) / 4095
    previous = None
    for volts in np.linspace(lo, hi, 20001):
        card.inject("disconnect", SUBDEV_AI, 5, volts=float(volts))  # a source on channel 5
        raw = card.read(SUBDEV_AI, 5, gain_code)
        if 0 < raw < 4095:  # the rails read NaN (out of range), as comedilib reads them
            assert abs(comedi_to_phys(raw, lo, hi, 4095) - volts) <= lsb / 2 + 1e-12
        if previous is not None:
            assert raw - previous in (0, 1)  # never skips a code
        previous = raw
    assert previous == 4095
    for volts, code in ((hi + 3.0, 4095), (lo - 3.0, 0), (1e9, 4095), (-1e9, 0)):
        card.inject("disconnect", SUBDEV_AI, 5, volts=volts)
        assert card.read(SUBDEV_AI, 5, gain_code) == code


def _tone_gain_db(freq: float) -> float:
    """Drive the potentiometer with a 2 rad tone at ``freq``; the A/D's amplitude in dB."""
    card = make_card(SensorParams(pot_noise=0.0, tacho_noise=0.0, filter_hz=10.0))
    sensors = card.sensors
    amplitude_v = 1.5 * 2.0
    t = np.arange(0, 2.0, H)
    codes = []
    for tk in t:
        sensors.step([2.0 * math.sin(2 * math.pi * freq * tk)], [0.0])
        codes.append(card.read(SUBDEV_AI, 0, 0))
    settled = t >= 1.0  # ten time constants
    volts = np.array([comedi_to_phys(c, -10.0, 10.0, 4095) for c in codes])[settled]
    basis = np.column_stack([np.sin(2 * math.pi * freq * t[settled]),
                             np.cos(2 * math.pi * freq * t[settled])])
    (a, b), *_ = np.linalg.lstsq(basis, volts, rcond=None)
    return 20 * math.log10(math.hypot(a, b) / amplitude_v)


def test_the_10_hz_filter_attenuates_3_db_at_10_hz_and_about_14_db_at_50_hz():
    assert _tone_gain_db(10.0) == pytest.approx(-3.01, abs=0.5)
    assert _tone_gain_db(50.0) == pytest.approx(-14.15, abs=0.7)
    assert _tone_gain_db(1.0) == pytest.approx(0.0, abs=0.1)


def test_the_d_a_and_amplifier_saturate_at_12_volts_and_are_linear_between():
    stage = OutputStage(OutputParams())
    lsb_motor = 24.0 / 4095
    for volts in np.linspace(-12.0, 12.0, 481):
        assert abs(stage.apply(float(volts)) - volts) <= lsb_motor / 2 + 1e-12
    for volts, rail in ((20.0, 12.0), (12.5, 12.0), (1e6, 12.0), (-20.0, -12.0), (-1e6, -12.0)):
        assert stage.apply(volts) == rail
    assert stage.code(20.0) == 4095 and stage.code(-20.0) == 0
    # A 0..5 V D/A (the jumper) with the amplifier's gain left too high still stops at +-12 V.
    jumper = OutputStage(OutputParams(da_range=5.0, gain=9.6, offset=2.5))
    assert jumper.apply(100.0) == 12.0 and jumper.apply(-100.0) == -12.0


def test_the_card_output_is_zero_until_enabled_and_follows_the_enable_bit():
    card = make_card(QUIET)
    card.write(SUBDEV_AO, 0, 4095)
    assert card.motor == [0.0] and card.read(SUBDEV_DI, 0) == 0
    card.write(SUBDEV_DO, 0, 1)
    assert card.motor == [12.0] and card.read(SUBDEV_DI, 0) == 1
    assert card.read(SUBDEV_DO, 0) == 1
    card.write(SUBDEV_AO, 0, 0)
    assert card.motor == [-12.0]
    card.write(SUBDEV_AO, 0, dac_code(3.0, 2.4, 5.0, 10.0, 4095))
    assert card.motor[0] == pytest.approx(3.0, abs=24.0 / 4095)
    card.write(SUBDEV_DO, 0, 0)
    assert card.motor == [0.0]
    card.advance(10)
    assert card.plant.velocities[0] == pytest.approx(0.0, abs=1e-6)  # no torque at all


def test_the_watchdog_disables_the_amplifier_when_the_writes_stop():
    card = make_card(QUIET, watchdog=0.1)
    card.write(SUBDEV_DO, 0, 1)
    card.write(SUBDEV_AO, 0, 4095)
    for _ in range(19):  # 95 ms of writes every 5 ms: stays on
        card.advance(1)
        card.write(SUBDEV_AO, 0, 4095)
    assert card.enabled
    card.advance(20)  # 100 ms of silence: still within the watchdog
    assert card.enabled
    card.step()
    assert not card.enabled and card.watchdog_tripped
    assert card.motor == [0.0] and card.read(SUBDEV_DI, 0) == 0
    card.write(SUBDEV_AO, 0, 4095)  # a late write alone does not re-enable it
    assert card.motor == [0.0]
    card.write(SUBDEV_DO, 0, 1)  # the enable bit does
    assert card.motor == [12.0] and not card.watchdog_tripped
    off = make_card(QUIET, watchdog=0.0)
    off.write(SUBDEV_DO, 0, 1)
    off.advance(1000)
    assert off.enabled


def test_the_watchdog_trips_on_wall_clock_time_while_card_time_stands_still():
    """Lockstep: card time stops with a dead controller; the wall clock does not."""
    card = make_card(QUIET, watchdog=0.1, wall_watchdog=0.5)
    wall = [1000.0]
    card.wall_clock = lambda: wall[0]
    card.write(SUBDEV_DO, 0, 1)
    card.write(SUBDEV_AO, 0, 4095)  # +12 V
    assert card.motor == [12.0]
    wall[0] += 0.5  # no advance, no write: card time stays at 0
    assert not card.check_wall_watchdog() and card.motor == [12.0]
    wall[0] += 0.01
    assert card.check_wall_watchdog()
    assert not card.enabled and card.watchdog_tripped and card.motor == [0.0]
    assert card.time == 0.0 and card.read(SUBDEV_DI, 0) == 0  # the wall clock did it
    card.write(SUBDEV_DO, 0, 1)  # the enable bit re-enables it, as after the card-time one
    assert card.motor == [12.0] and not card.watchdog_tripped
    off = make_card(QUIET, wall_watchdog=0.0)
    off.write(SUBDEV_DO, 0, 1)
    wall_off = off.wall_clock() + 1e6
    off.wall_clock = lambda: wall_off
    assert not off.check_wall_watchdog() and off.enabled


def _std_of_channel(card: DaqCard, channel: int, n: int = 20000) -> float:
    codes = []
    for _ in range(n):
        card.step()
        codes.append(card.read(SUBDEV_AI, channel, 3))  # +-1.25 V: LSB 0.6 mV
    return float(np.std([comedi_to_phys(c, -1.25, 1.25, 4095) for c in codes]))


def test_sensor_noise_has_the_configured_standard_deviation():
    card = make_card(SensorParams(pot_noise=0.02, tacho_noise=0.005, filter_hz=0.0))
    assert _std_of_channel(card, 0) == pytest.approx(0.02, rel=0.05)
    card.reset()
    assert _std_of_channel(card, 1) == pytest.approx(0.005, rel=0.05)


def test_faults_freeze_add_noise_disconnect_and_clear():
    card = make_card(QUIET, watchdog=0.0)
    card.write(SUBDEV_DO, 0, 1)
    card.write(SUBDEV_AO, 0, 3000)  # about +5.6 V: the joint turns
    card.advance(20)
    card.inject("freeze", SUBDEV_AI, 0)
    frozen = card.read(SUBDEV_AI, 0, 0)
    card.advance(20)
    assert card.read(SUBDEV_AI, 0, 0) == frozen
    card.inject("clear")
    assert card.read(SUBDEV_AI, 0, 0) > frozen
    card.inject("noise", SUBDEV_AI, 1, std=0.05)
    card.inject("disconnect", SUBDEV_AI, 0, volts=0.0)
    assert card.read(SUBDEV_AI, 0, 0) == 2048  # 0 V
    card.inject("clear")
    card.write(SUBDEV_AO, 0, 2048)
    card.advance(200)  # let it come to rest
    card.inject("noise", SUBDEV_AI, 1, std=0.05)
    assert _std_of_channel(card, 1, 5000) == pytest.approx(0.05, rel=0.08)
    card.inject("disconnect", SUBDEV_AO, 0)
    assert card.motor == [0.0]
    card.inject("clear")
    assert card.motor != [0.0]
    with pytest.raises(CardError):
        card.inject("melt", SUBDEV_AI, 0)


def test_requests_outside_the_card_are_refused():
    card = make_card()
    for call in (lambda: card.read(SUBDEV_AI, 16, 0), lambda: card.read(SUBDEV_AI, 0, 4),
                 lambda: card.write(SUBDEV_AO, 1, 0), lambda: card.write(SUBDEV_AO, 0, 4096),
                 lambda: card.write(SUBDEV_DO, 16, 1), lambda: card.write(SUBDEV_DO, 0, 2),
                 lambda: card.write(SUBDEV_AI, 0, 1), lambda: card.read(7, 0, 0)):
        with pytest.raises(CardError):
            call()


def test_ideal_sensors_read_the_shaft_through_the_a_d_only():
    card = make_card(SensorParams(enabled=False))
    card.write(SUBDEV_DO, 0, 1)
    card.write(SUBDEV_AO, 0, 2600)
    card.advance(100)
    q, qd = card.plant.positions[0], card.plant.velocities[0]
    assert card.read(SUBDEV_AI, 0, 0) == Adc(12, 10.0).to_raw(1.5 * q)
    assert card.read(SUBDEV_AI, 1, 0) == Adc(12, 10.0).to_raw(5.0 * qd)


# The wiring is the rig table's (one table for the drivers and the card), so the errors name
# the rig's keys.
@pytest.mark.parametrize("rig, card, key", [
    ({"joints": {"joint1": {"pot_channel": 0, "tacho_channel": 0}}}, {},
     "rig.joints.joint1.tacho_channel"),
    ({"joints": {"joint1": {"pot_channel": 16}}}, {}, "rig.joints.joint1.pot_channel"),
    ({"joints": {"joint1": {"pot_range": 4}}}, {}, "rig.joints.joint1.pot_range"),
    ({"joints": {"joint1": {"ao_channel": 1}}}, {}, "rig.joints.joint1.ao_channel"),
    ({"joints": {"joint2": {"pot_gain": 1.0}}}, {}, "rig.joints.joint2"),
    ({"da_range": 7.0}, {}, "rig.da_range"),
    ({"pot_gain": 0.0}, {}, "rig.pot_gain"),
    ({"pot_channel": 3}, {}, "rig.pot_channel"),
    ({"enable_bit": 16}, {}, "rig.enable_bit"),
    ({"pot_gian": 1.5}, {}, "rig.pot_gian"),
    ({}, {"watchdog": -1.0}, "emulator.card.watchdog"),
])
def test_card_config_errors_name_the_key(rig, card, key):
    with pytest.raises(ConfigError) as info:
        make_card(QUIET, rig, **card)
    assert info.value.key == key and info.value.file == "test.toml"


@pytest.mark.parametrize(("da_range", "table"), [
    (10.0, [(-10.0, 10.0), (-5.0, 5.0), (-2.5, 2.5), (-1.25, 1.25)]),  # range_pcl818l_h_ai
    (5.0, [(-5.0, 5.0), (-2.5, 2.5), (-1.25, 1.25), (-0.625, 0.625)]),  # range_pcl818l_l_ai
])
def test_the_range_jumper_sets_the_a_d_table_with_the_d_a_range_as_on_the_pcl818l(
        da_range, table):
    """comedi's pcl818 driver, board pcl818l: option [4] = 1 or 10 (the jumper) gives the
    +-10 V A/D table and the 0..10 V D/A; without it, +-5 V and 0..5 V. The emulated card's
    hello reports the table of its jumper, and its A/D converts on it."""
    from pathlib import Path

    from emulator.config import load_emulator_config, parse_settings
    from emulator.server import make_card

    step = Path(__file__).resolve().parents[1] / "configs" / "step.toml"
    config = load_emulator_config(step, [f"rig.da_range={da_range}"])
    card = make_card(config, parse_settings(config))
    info = card.info()
    assert [tuple(r) for r in info["ai"]["ranges"]] == table
    assert info["ao"]["ranges"] == [[0.0, da_range]]
    lo, hi = table[3]
    volts = hi * 0.99  # just inside the smallest range: a reading, on that range's scale
    card.inject("disconnect", SUBDEV_AI, 5, volts=volts)
    code = card.read(SUBDEV_AI, 5, 3)
    assert 0 < code < 4095 and abs(comedi_to_phys(code, lo, hi, 4095) - volts) <= (hi - lo) / 4095
    card.inject("disconnect", SUBDEV_AI, 5, volts=table[0][1] + 0.1)  # beyond range 0: the rail
    assert card.read(SUBDEV_AI, 5, 0) == 4095


def _state(card: DaqCard) -> tuple:
    """Everything a read or the next step depends on."""
    s = card.sensors
    return (card.steps, card.enabled, card.watchdog_tripped, list(card.motor),
            list(card.plant.positions), list(card.plant.velocities),
            copy.deepcopy(card.plant.states), list(s.pot_filtered), list(s.tacho),
            s._noise.take(3))


@pytest.mark.parametrize("steps", [1, 2, 7, 10, 23, 401])
def test_a_realtime_catch_up_of_n_steps_is_n_steps_to_the_bit(steps):
    """``run(n)`` (a realtime card catching up to the present before a request, on the
    batch paths) leaves the card as n ``step()`` calls do, noise draws included; past the
    watchdog (401 steps of silence > 0.1 s) it trips at the same step."""
    cards = []
    for _ in range(2):
        card = make_card(SensorParams(), watchdog=0.1)  # the rig's noise and 10 Hz filter
        card.write(SUBDEV_DO, card.params.enable_bit, 1)
        card.write(SUBDEV_AO, 0, 3000)
        card.advance(3)
        cards.append(card)
    batch, stepped = cards
    batch.run(steps)
    for _ in range(steps):
        stepped.step()
    assert _state(batch) == _state(stepped)
    assert batch.watchdog_tripped == (steps > 200 - 30)  # 0.1 s = 200 steps after the write
