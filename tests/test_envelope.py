"""The safety envelope (rtloop/core/envelope.py): every value that reaches an actuator passes it.

Each attack on it as a test that reproduces it: a vmax above what the hardware can
apply (the card's supply, in-process and through the emulator's hello; the CAN drive's
V_in x max duty) is refused at start with exit 2; a spoofed STATUS_5 V_in never makes the
driver send |duty| above vmax / nominal V_in; limits trip within one tick; a reference beyond
the position limit is refused at load and clipped in the tick; gains are bounded.
"""

from __future__ import annotations

import dataclasses
import math
import random

import can
import pytest
from controller_cases import CASES
from hypothesis import given, settings
from hypothesis import strategies as st
from test_can_link import Rows, Sniffer, VirtualDrive, run, virtual_config

from drivers.base import Driver, Sample
from emulator import can_server
from emulator.config import parse_emulator_config
from rtloop.config.schema import load_config
from rtloop.core.clock import LockstepClock
from rtloop.core.envelope import Envelope, clamp
from rtloop.core.loop import Loop
from rtloop.errors import ConfigError, ExitCode, FaultError
from rtloop.tools.cli import main
from rtloop.wire import vesc
from runs import CONFIGS, OFFLINE, OFFLINE_ARGS

STEP = CONFIGS / "step.toml"


# ---------------------------------------------------------------------------- the voltage


class Hardware(Driver):
    """A joint that reports whatever the test scripts, behind hardware that can apply at most
    ``bound`` volts (or a bound that changes per tick); keeps every voltage it is told."""

    kind = "scripted"

    def __init__(self, samples, bound=math.inf):
        self.samples, self.bound = list(samples), bound
        self.written: list[list[float]] = []
        self.k = 0

    def read(self) -> Sample:
        q, qd = self.samples[min(self.k, len(self.samples) - 1)]
        return Sample(self.k * 0.005, [q], [qd])

    def voltage_bounds(self):
        return [self.bound(self.k) if callable(self.bound) else self.bound]

    def write(self, voltages):
        self.written.append(list(voltages))
        self.k += 1

    def safe_stop(self):
        self.written.append([0.0])


def scripted_run(samples, *overrides, bound=math.inf, duration="0.1"):
    config = load_config(STEP, [*OFFLINE, "run.duration=" + duration, *overrides])
    hardware = Hardware(samples, bound)
    rows = Rows()
    loop = Loop(config, hardware, LockstepClock(config.run.period), sinks=[rows])
    return loop, hardware, loop.run(), rows.rows


def test_a_vmax_above_what_the_hardware_can_apply_is_refused_at_start_with_exit_2():
    loop, hardware, result, rows = scripted_run([(0.0, 0.0)], bound=10.0)
    assert result.exit_code == ExitCode.CONFIG
    assert "joints.joint1.vmax" in result.message and str(STEP) in result.message
    assert "10 V" in result.message
    assert rows == [] and hardware.written == [[0.0]]  # nothing but the safe stop


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.0, 30.0), min_size=1, max_size=30))
def test_no_voltage_beyond_vmax_or_what_the_hardware_can_apply_at_that_tick(bounds):
    # The hardware's bound moves per tick (a drive's V_in): the envelope follows it, and the log
    # says what the hardware was told. The first bound is the one admitted at start.
    bounds = [max(bounds[0], 12.0)] + bounds[1:]
    loop, hardware, result, rows = scripted_run(
        [(0.0, 0.0)], "joints.joint1.controller.kind=\"without_rac\"",
        'joints.joint1.reference={kind = "step", final = 1.5}',
        bound=lambda k: bounds[min(k, len(bounds) - 1)])
    applied = loop.columns.index("joint1.voltage_applied")
    for k, (voltages, row) in enumerate(zip(hardware.written, rows)):
        bound = bounds[min(k, len(bounds) - 1)]
        assert abs(voltages[0]) <= min(12.0, bound)
        assert row[applied] == voltages[0]  # the log is what the hardware was told
    assert result.exit_code == ExitCode.OK


def test_a_vmax_raised_at_run_time_never_passes_the_hardware_bound():
    # Whatever reaches the loop's vmax at a tick boundary (the channel refuses it; this is
    # anything that went around), the bound of the hardware holds from that tick on.
    config = load_config(STEP, [*OFFLINE,
                                "run.duration=0.1", 'joints.joint1.controller.kind="without_rac"',
                                'joints.joint1.reference={kind = "step", final = 1.5}'])
    hardware = Hardware([(0.0, 0.0)], bound=12.0)
    rows = Rows()
    loop = Loop(config, hardware, LockstepClock(config.run.period), sinks=[rows])
    tick = loop.tick

    def tick_with_a_change(k):
        if k == 5:
            loop.vmax[0] = 100.0
        tick(k)

    loop.tick = tick_with_a_change
    assert loop.run().exit_code == ExitCode.OK
    applied = [r[loop.columns.index("joint1.voltage_applied")] for r in rows.rows]
    requested = [r[loop.columns.index("joint1.voltage_command")] for r in rows.rows]
    assert max(requested) > 90.0 and max(applied) == 12.0
    assert [v[0] for v in hardware.written[:-1]] == applied
    envelope = loop.envelope
    with pytest.raises(ConfigError, match="joints.joint1.vmax: 100 V is more than"):
        envelope.check_vmax(0, 100.0, "x.toml")  # what a run-time change gets told


def test_limits_changed_at_a_tick_boundary_trip_within_one_tick():
    # The envelope reads its limits each tick: a tightened limit trips at the next tick.
    samples = [(0.01 * k, 0.0) for k in range(20)]
    config = load_config(STEP, [*OFFLINE, "run.duration=0.1"])
    hardware = Hardware(samples)
    loop = Loop(config, hardware, LockstepClock(config.run.period))
    tick = loop.tick

    def tick_with_a_change(k):
        if k == 8:
            loop.envelope.position_limit[0] = 0.075
        tick(k)

    loop.tick = tick_with_a_change
    result = loop.run()
    assert result.exit_code == ExitCode.LIMIT and result.ticks == 8  # q = 0.08 at tick 8


@given(st.floats(allow_nan=True, allow_infinity=True), st.floats(1e-3, 1e3),
       st.floats(0.0, 1e4) | st.just(math.inf), st.booleans())
def test_the_envelope_voltage_is_finite_within_vmax_and_the_hardware(requested, vmax, bound,
                                                                     armed):
    config = load_config(STEP, [*OFFLINE, f"joints.joint1.vmax={vmax}"])
    envelope = Envelope(config.joints, config.run.period)
    if armed:
        envelope.latch.reset()
    v = envelope.voltage(0, requested, bound)
    assert math.isfinite(v) and abs(v) <= min(vmax, bound)
    if not armed:
        assert v == 0.0
    elif math.isfinite(requested) and abs(requested) <= min(vmax, bound):
        assert v == requested


def test_vmax_above_the_in_process_output_stage_supply_is_refused(tmp_path, capsys):
    code = main(["run", str(STEP), *OFFLINE_ARGS, "--set", "joints.joint1.vmax=20", "--set",
                 "run.duration=0.1", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == ExitCode.CONFIG
    assert "joints.joint1.vmax: 20 V is more than the hardware can apply (12 V" in err
    assert "Traceback" not in err


def test_vmax_above_the_card_supply_told_by_the_emulator_hello_is_refused(tmp_path, capsys):
    # The card's amplifier saturates at 10 V here: its hello says so, the daq driver reports it.
    # (The card's supply is the rig table's; one that really differs is [emulator.truth]'s.)
    code = main(["run", str(STEP), *OFFLINE_ARGS, "--set", 'driver.kind="daq"', "--set",
                 "emulator.truth.supply=10.0", "--set", "run.duration=0.1",
                 "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == ExitCode.CONFIG
    assert "joints.joint1.vmax: 12 V is more than the hardware can apply (10 V" in err


# ------------------------------------------------- what the D/A and the amplifier can give

SLOW_AMPLIFIER = "rig.joints.joint1.amplifier_gain=1.92"  # 0..10 V at the D/A: +-9.6 V


@pytest.mark.parametrize("link", [("driver.inprocess.output.enabled=true",),
                                  ("driver.inprocess.output.enabled=false",),
                                  ('driver.kind="daq"',)],
                         ids=["in-process stage", "in-process", "emulator"])
def test_vmax_12_with_a_1_92_amplifier_is_refused_naming_both_keys(tmp_path, capsys, link):
    # The D/A's 0..10 V through 1.92 V/V about 5 V: the motor gets at most +-9.6 V, whatever
    # the 12 V supply allows; on or off the modelled stage, through the card's hello too.
    args = ["run", str(STEP), *OFFLINE_ARGS, "--set", SLOW_AMPLIFIER, "--set",
            "run.duration=0.1", "--out", str(tmp_path)]
    for override in link:
        args += ["--set", override]
    code = main(args)
    err = capsys.readouterr().err
    assert code == ExitCode.CONFIG, err
    assert f"{STEP}: joints.joint1.vmax: 12 V is more than the hardware can apply (9.6 V: " \
           "rig.joints.joint1.amplifier_gain = 1.92 V/V on the D/A's 0..10 V" in err
    assert "Traceback" not in err and not list(tmp_path.iterdir())  # nothing ran


# A slow amplifier; a dead band with an offset off the D/A's middle (-0.24 V at the motor for a
# 0 V code's worth of calibration, 9.4 V the most it gives the negative side).
RIGS = [(SLOW_AMPLIFIER, "joints.joint1.vmax=9.6"),
        ("rig.dead_band=0.4", "rig.amplifier_offset=5.1", "rig.amplifier_gain=1.92",
         "joints.joint1.vmax=9.4")]


class PlantInputs:
    """Keeps what a plant is given each time it advances (a control period, in lockstep)."""

    def __init__(self, plant) -> None:
        self.voltages: list[list[float]] = []
        advance = plant.advance

        def recorded(voltages, h, steps):
            self.voltages.append(list(voltages))
            return advance(voltages, h, steps)

        plant.advance = recorded


def applied_against_the_plant(config, driver, plant):
    """voltage_applied of each tick and what the plant got in that tick's period."""
    rows = Rows()
    inputs = PlantInputs(plant)
    loop = Loop(config, driver, LockstepClock(config.run.period), sinks=[rows])
    result = loop.run()
    assert result.exit_code == ExitCode.OK, result.message
    applied = [r[loop.columns.index("joint1.voltage_applied")] for r in rows.rows]
    return applied, [v[0] for v in inputs.voltages]


@pytest.mark.parametrize("rig", RIGS, ids=["1.92 V/V", "dead band, offset"])
@pytest.mark.parametrize("stage", [True, False], ids=["stage", "no stage"])
def test_voltage_applied_is_what_the_in_process_plant_gets(rig, stage):
    from drivers import make_driver

    config = load_config(STEP, [*OFFLINE, "run.duration=6.0", *rig,
                                f"driver.inprocess.output.enabled={str(stage).lower()}"])
    driver = make_driver(config)
    applied, plant = applied_against_the_plant(config, driver, driver.plant)
    assert len(applied) == len(plant) == config.run.ticks
    assert applied == plant  # every tick, to the bit
    # it saturated: vmax at the amplifier, less the dead band at the motor (the modelled stage)
    band = config.rig.joints[0].dead_band if stage else 0.0
    assert max(map(abs, applied)) == pytest.approx(config.joints[0].vmax - band, abs=0.003)


@pytest.mark.parametrize("rig", RIGS, ids=["1.92 V/V", "dead band, offset"])
def test_voltage_applied_is_what_the_emulator_s_plant_gets(tmp_path, rig):
    from test_emulator_link import ServerThread

    from drivers import make_driver

    server = ServerThread(f"ipc://{tmp_path}/daq.ipc", "lockstep", *rig)
    try:
        config = load_config(STEP, [*OFFLINE, "run.duration=6.0", *rig, 'driver.kind="daq"',
                                    f'driver.daq.endpoint="{server.server.endpoint}"',
                                    "driver.daq.timeout=1.0"])
        applied, plant = applied_against_the_plant(config, make_driver(config),
                                                   server.card.plant)
    finally:
        server.close()
    assert len(applied) == len(plant) == config.run.ticks
    assert applied == plant
    band = config.rig.joints[0].dead_band
    assert max(map(abs, applied)) == pytest.approx(config.joints[0].vmax - band, abs=0.003)


# ---------------------------------------------------------------------------- CAN: V_in


class SpoofedSupply:
    """An attacker on the wire between the drive and the driver: from command ``after`` on,
    every STATUS_5 the drive sends claims the V_in that ``claim(k)`` says (its real supply
    stays 24 V). Records each claim."""

    def __init__(self, bus: can.BusABC, claim, after: int) -> None:
        self.bus, self.claim, self.after = bus, claim, after
        self.status5 = 0
        self.claims: list[float] = []

    def send(self, msg: can.Message, timeout=None) -> None:
        packet, _ = vesc.split_id(msg.arbitration_id)
        if packet == vesc.STATUS_5:
            self.status5 += 1
            if self.status5 > self.after:
                v_in = self.claim(self.status5)
                tacho = vesc.decode_status_5(msg.data).tachometer
                msg = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=True,
                                  data=vesc.encode_status_5(tacho, v_in))
                self.claims.append(v_in)
        self.bus.send(msg, timeout)

    def __getattr__(self, name):
        return getattr(self.bus, name)


class SpoofedDrive(VirtualDrive):
    def __init__(self, config, claim, after: int = 20) -> None:
        super().__init__(config)
        self.spoof = SpoofedSupply(self.bus, claim, after)
        self.emu = can_server.build_drives(parse_emulator_config(config.raw, config.file),
                                           self.spoof)


def duties(frames) -> list[float]:
    return [vesc.decode_set_duty(m.data) for m in frames
            if m.arbitration_id == vesc.frame_id(vesc.SET_DUTY, 1)]


def test_a_spoofed_v_in_of_1_5_volts_is_a_driver_fault_and_never_a_big_duty():
    # On main: V_in = 1.5 V made the driver send duty 8.0, the drive applied 22.8 V for 1.2 s.
    config = virtual_config("run.duration=1.0")
    sniffer = Sniffer(config.driver.channel)
    result, data, columns, _ = run(config, SpoofedDrive(config, lambda k: 1.5))
    sent = duties(sniffer.frames())
    assert result.exit_code == ExitCode.DRIVER
    assert "V_in = 1.5 V" in result.message and "driver.can.v_in_range" in result.message
    assert max(abs(d) for d in sent) <= 12.0 / 24.0 + 1e-5  # vmax / nominal V_in
    assert sent[-1] == 0.0 and result.ticks < 25


def test_a_v_in_jump_within_the_range_is_a_driver_fault():
    config = virtual_config("run.duration=1.0")
    result, _, _, _ = run(config, SpoofedDrive(config, lambda k: 12.0))
    assert result.exit_code == ExitCode.DRIVER
    assert "faster than 100 V/s" in result.message and "V_in = 12.0 V" in result.message


def test_whatever_v_in_a_frame_claims_the_duty_stays_within_vmax_over_the_nominal_v_in():
    # The plausibility checks opened wide, so that every claim is taken: the duty bound alone
    # must hold, and the log must say what the duty sent represents at the V_in claimed.
    config = virtual_config("run.duration=1.0", "driver.can.v_in_range=[1.0, 1000.0]",
                            "driver.can.v_in_rate=1e6")
    rng = random.Random(1)
    claims = [round(rng.uniform(1.5, 100.0), 1) for _ in range(1000)]
    drive = SpoofedDrive(config, lambda k: claims[k % len(claims)], after=5)
    sniffer = Sniffer(config.driver.channel)

    class VinAtWrite:
        """A sink (called after each write): the V_in the driver held for that write."""

        def __init__(self) -> None:
            self.v_in: list[float] = []

        def record(self, row) -> None:
            self.v_in.append(driver_ref[0]._states[0].v_in)

    driver_ref: list = []
    from drivers import make_driver
    from rtloop.core.clock import make_clock

    driver = make_driver(config)
    driver_ref.append(driver)
    seen, rows = VinAtWrite(), Rows()
    loop = Loop(config, driver, make_clock("lockstep", config.run.period), sinks=[rows, seen])
    with drive:
        result = loop.run()
    sent = duties(sniffer.frames())
    assert result.exit_code == ExitCode.OK, result.message
    assert len(drive.spoof.claims) > 150 and min(seen.v_in) < 5.0  # the claims were taken
    assert max(abs(d) for d in sent) <= 12.0 / 24.0 + 1e-5
    applied = loop.columns.index("joint1.voltage_applied")
    for duty, v_in, row in zip(sent, seen.v_in, rows.rows):
        assert abs(row[applied]) <= 12.0
        assert duty * v_in == pytest.approx(row[applied], abs=1e-4 * v_in)  # what was told


def test_a_can_supply_too_low_for_vmax_is_refused_at_start_with_exit_2():
    config = virtual_config("emulator.can.v_in=12.0")
    result, data, _, _ = run(config, VirtualDrive(config))
    assert result.exit_code == ExitCode.CONFIG and len(data) == 0
    assert "joints.joint1.vmax: 12 V is more than the hardware can apply (11.4 V" in result.message


def test_a_v_in_range_upside_down_is_a_config_error():
    with pytest.raises(ConfigError, match="driver.can.v_in_range: must be"):
        virtual_config("driver.can.v_in_range=[30.0, 10.0]")


# ---------------------------------------------------------------------------- limits


@pytest.mark.parametrize("name", ["step", "step_without_rac", "cycloid", "two_link", "can_step",
                                  "identify"])
def test_every_shipped_config_sets_position_and_speed_limits(name):
    from rtloop.identify.config import load_identify_config

    path = CONFIGS / f"{name}.toml"
    config = load_identify_config(path)[0] if name == "identify" else load_config(path)
    for joint in config.joints:
        assert joint.position_limit is not None and joint.position_limit <= 2.5
        assert joint.speed_limit is not None and joint.speed_limit <= 3.0


def test_a_position_limit_trips_within_one_tick():
    samples = [(0.0, 0.0)] * 10 + [(2.0001, 0.0)]
    loop, hardware, result, rows = scripted_run(samples)  # step.toml: +-2 rad
    assert result.exit_code == ExitCode.LIMIT and "position 2.0001 rad" in result.message
    assert result.ticks == 10  # the tick that read it wrote nothing but the safe stop
    assert hardware.written[-1] == [0.0] and len(hardware.written) == 11


def test_a_speed_limit_trips_within_one_tick():
    loop, hardware, result, rows = scripted_run([(0.0, 0.0)] * 4 + [(0.0, -1.6)])
    assert result.exit_code == ExitCode.LIMIT and "speed -1.6000 rad/s" in result.message
    assert result.ticks == 4


def test_a_reference_beyond_the_position_limit_is_refused_at_load(capsys):
    code = main(["run", str(STEP), *OFFLINE_ARGS,
                 "--set", 'joints.joint1.reference={kind="hold", value=1e9}'])
    err = capsys.readouterr().err
    assert code == ExitCode.CONFIG and "Traceback" not in err
    assert "joints.joint1.reference: ranges over [1e+09, 1e+09] rad, beyond the position " \
           "limit +-2 rad" in err


@pytest.mark.parametrize("reference", [
    '{kind="step", final=-2.5}', '{kind="steps", times=[1, 2], values=[1.5, 1.0]}',
    '{kind="ramp", slope=0.2}', '{kind="sine", amplitude=1.5, frequency=1, offset=0.6}',
    '{kind="cycloid", distance=3.0, duration=5.0}', '{kind="table", points=[[0, 0], [1, 2.1]]}',
])
def test_every_signal_kind_is_refused_when_its_range_passes_the_limit(reference):
    with pytest.raises(ConfigError, match="beyond the position limit"):
        load_config(STEP, [*OFFLINE, f"joints.joint1.reference={reference}"])


def test_a_ramp_within_the_limit_over_the_run_is_accepted():
    config = load_config(STEP, [*OFFLINE, 'joints.joint1.reference={kind="ramp", slope=0.09}'])
    assert config.joints[0].reference.bounds(20.0) == (0.0, pytest.approx(1.8))


def test_the_reference_is_clipped_in_the_tick_whatever_a_signal_returns():
    class Wild:
        def value(self, t):
            return 1e9 if t > 0.02 else -1e9

    config = load_config(STEP, [*OFFLINE, "run.duration=0.05"])
    hardware = Hardware([(0.0, 0.0)])
    loop = Loop(config, hardware, LockstepClock(config.run.period), sinks=[rows := Rows()])
    loop.references[0] = Wild()
    assert loop.run().exit_code == ExitCode.OK
    reference = [r[loop.columns.index("joint1.reference")] for r in rows.rows]
    assert set(reference) == {-2.0, 2.0}


def test_a_nan_reference_is_a_controller_fault():
    class Broken:
        def value(self, t):
            return float("nan")

    config = load_config(STEP, [*OFFLINE, "run.duration=0.05"])
    hardware = Hardware([(0.0, 0.0)])
    loop = Loop(config, hardware, LockstepClock(config.run.period))
    loop.references[0] = Broken()
    result = loop.run()
    assert result.exit_code == ExitCode.CONTROLLER and "reference is not finite" in result.message
    assert hardware.written == [[0.0]]


# ---------------------------------------------------------------------------- gains


@pytest.mark.parametrize("key", [
    "joints.joint1.controller.K=[1e308, 16]", "joints.joint1.controller.K0=1e7",
    "joints.joint1.controller.rac.mu_integral=[1e308]",
    "joints.joint1.controller.rac.mu0_initial=[-1e308, 0]",
    "joints.joint1.controller.rac.theta_weights=[1e308, 1, 1e-3]",
    "joints.joint1.controller.rac.antiwindup_gain=1e9",
    "joints.joint1.controller.pid.kp=1e308", "joints.joint1.controller.pid.ki=1e7",
    "joints.joint1.controller.pid.kd=1e7",
    "joints.joint1.controller.pd_gravity.gravity_voltage=1e9",
])
def test_gains_are_finite_and_bounded(key):
    with pytest.raises(ConfigError, match="must be (<=|>=) "):
        load_config(STEP, [*OFFLINE, key])


def test_arming_a_run_empties_the_plausibility_window():
    # A run that ends with the joint at 1 rad, then a run that starts at 0 rad: the window of
    # the first must not make the second's first ticks look like a jump of 1 rad.
    config = load_config(STEP, [*OFFLINE,
                                "run.duration=0.2", "joints.joint1.limits.plausibility=0.05"])
    hardware = Hardware([(1.0, 0.0)])
    loop = Loop(config, hardware, LockstepClock(config.run.period))
    assert loop.run().exit_code == ExitCode.OK
    hardware.samples, hardware.k = [(0.0, 0.0)], 0
    assert loop.run().exit_code == ExitCode.OK


# ---------------------------------------------------------------------------- each check alone


def envelope(*overrides):
    """The envelope of configs/step.toml (vmax 12 V, +-2 rad, +-1.5 rad/s), armed."""
    config = load_config(STEP, [*OFFLINE, *overrides])
    env = Envelope(config.joints, config.run.period)
    env.arm()
    return env


def position_envelope():
    """The envelope of a joint whose drive takes a position (max 1.5 rad), armed."""
    config = CASES["forward"]()
    env = Envelope(config.joints, config.run.period)
    env.arm()
    return env


@pytest.mark.parametrize(("requested", "applied"), [
    (5.0, 5.0), (-5.0, -5.0), (12.0, 12.0), (12.5, 12.0), (-12.5, -12.0),
    (math.inf, 12.0), (-math.inf, -12.0), (math.nan, 0.0)])
def test_clamp_keeps_what_fits_cuts_to_the_rail_and_makes_nan_zero(requested, applied):
    assert clamp(requested, 12.0) == applied


def test_the_voltage_is_within_vmax_or_the_hardware_whichever_is_less_and_0_when_latched():
    env = envelope()
    assert env.voltage(0, 20.0, math.inf) == 12.0 and env.voltage(0, -20.0, 15.0) == -12.0
    assert env.voltage(0, 20.0, 5.0) == 5.0 and env.voltage(0, -20.0, 5.0) == -5.0
    assert env.voltage(0, 3.0, 5.0) == 3.0 and env.voltage(0, math.nan, 5.0) == 0.0
    assert env.command(0, 20.0, 5.0, 1.0) == 5.0  # not a position command: the position unused
    assert env.safe_value(0, 1.0) == 0.0
    env.latch.trip("a fault")
    assert env.voltage(0, 3.0, 5.0) == 0.0 and env.command(0, 3.0, 5.0, 1.0) == 0.0


def test_a_position_command_is_bounded_and_its_safe_value_is_the_position_held():
    env = position_envelope()
    env.positions = [0.25]
    assert env.position_command(0, 1.0, math.inf) == 1.0
    assert env.position_command(0, 2.0, math.inf) == 1.5  # its actuator's max
    assert env.position_command(0, -2.0, 1.0) == -1.0  # the driver's bound, the lesser
    assert env.position_command(0, 1.2, 1.25) == 1.2
    assert env.position_command(0, math.nan, 1.0) == 0.25  # NaN: hold where it is
    assert env.command(0, math.nan, 1.0, 0.75) == 0.75
    assert env.safe_value(0, 0.75) == 0.75
    env.latch.trip("a fault")
    assert env.position_command(0, 1.0, 1.0) == 0.25 and env.command(0, 1.0, 1.0, -0.5) == -0.5


def test_the_envelope_boots_tripped_until_armed():
    config = load_config(STEP, OFFLINE)
    env = Envelope(config.joints, config.run.period)
    assert env.voltage(0, 3.0, math.inf) == 0.0
    env.arm()
    assert env.voltage(0, 3.0, math.inf) == 3.0


@pytest.mark.parametrize(("position", "velocity", "code"), [
    (2.0, 0.0, None), (-2.0, 0.0, None), (0.0, 1.5, None), (0.0, -1.5, None),
    (2.001, 0.0, ExitCode.LIMIT), (-2.001, 0.0, ExitCode.LIMIT),
    (0.0, 1.501, ExitCode.LIMIT), (0.0, -1.501, ExitCode.LIMIT),
    (math.nan, 0.0, ExitCode.SENSOR), (0.0, math.nan, ExitCode.SENSOR),
    (math.inf, 0.0, ExitCode.SENSOR), (0.0, -math.inf, ExitCode.SENSOR)])
def test_a_sensor_value_at_its_limit_passes_and_beyond_it_trips(position, velocity, code):
    env = envelope("joints.joint1.limits.plausibility=0")  # the limits alone
    if code is None:
        env.check_sensor(0, position, velocity)
        return
    with pytest.raises(FaultError) as caught:
        env.check_sensor(0, position, velocity)
    assert caught.value.exit_code == code and "joint joint1" in str(caught.value)


def test_a_joint_without_limits_takes_any_finite_value():
    config = load_config(STEP, [*OFFLINE, "joints.joint1.limits.plausibility=0"])
    joint = dataclasses.replace(config.joints[0], position_limit=None, speed_limit=None)
    env = Envelope([joint], config.run.period)
    env.check_sensor(0, 1e300, -1e300)
    assert env.reference(0, -1e300, 0.0) == -1e300


def test_the_plausibility_check_trips_beyond_its_tolerance_and_0_turns_it_off():
    # a window of 20 ticks; the position jumps 0.1 rad while the tacho says still
    for tolerance, trips in (("0.05", True), ("0.1", False), ("0", False)):
        env = envelope(f"joints.joint1.limits.plausibility={tolerance}")
        for _ in range(20):
            env.check_sensor(0, 0.0, 0.0)
        if trips:
            told = (r"joint1: the position moved 0\.100 rad unlike the velocity over 100 ms "
                    r"\(limit 0\.05 rad\): a frozen, noisy or disconnected sensor\?")
            with pytest.raises(FaultError, match=told) as caught:
                env.check_sensor(0, 0.1, 0.0)
            assert caught.value.exit_code == ExitCode.SENSOR
        else:
            env.check_sensor(0, 0.1, 0.0)


def test_the_plausibility_window_is_the_joint_s_own():
    env = envelope("joints.joint1.limits.plausibility=0.05",
                   "joints.joint1.limits.plausibility_window=5")
    for _ in range(5):
        env.check_sensor(0, 0.0, 0.0)
    with pytest.raises(FaultError, match="over 25 ms"):  # 5 ticks of 5 ms, not the default 20
        env.check_sensor(0, 0.1, 0.0)


def test_the_plausibility_check_integrates_over_the_hardware_s_own_sample_time():
    # 1 rad/s for 20 samples 10 ms apart (a stall stretches the sampling): 0.2 rad travelled,
    # which one period of 5 ms per sample would count as 0.1 rad
    env = envelope("joints.joint1.limits.plausibility=0.05")
    for i in range(21):
        env.check_sensor(0, 0.01 * i, 1.0, 0.01)
    with pytest.raises(FaultError):
        envelope_run = envelope("joints.joint1.limits.plausibility=0.05")
        for i in range(21):
            envelope_run.check_sensor(0, 0.01 * i, 1.0)
    env = envelope("joints.joint1.limits.plausibility=0.05")
    for i in range(40):  # no time told: one period (5 ms) between samples
        env.check_sensor(0, 0.005 * i, 1.0)


def test_arming_empties_the_plausibility_window():
    env = envelope("joints.joint1.limits.plausibility=0.05")
    for _ in range(20):
        env.check_sensor(0, 1.0, 0.0)
    env.arm()
    for _ in range(21):
        env.check_sensor(0, 0.0, 0.0)


@pytest.mark.parametrize(("reference", "clipped"), [
    (1.5, 1.5), (2.0, 2.0), (2.5, 2.0), (-2.5, -2.0), (-2.0, -2.0), (-1.0, -1.0)])
def test_the_reference_is_clipped_to_the_position_limit(reference, clipped):
    assert envelope().reference(0, reference, 0.0) == clipped


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_a_non_finite_reference_or_command_is_a_controller_fault(value):
    env = envelope()
    with pytest.raises(FaultError, match=r"joint joint1: the reference is not finite .* at "
                                         r"t = 0\.250 s") as caught:
        env.reference(0, value, 0.25)
    assert caught.value.exit_code == ExitCode.CONTROLLER
    with pytest.raises(FaultError, match=r"joint joint1: the controller's voltage is not "
                                         r"finite .* at t = 0\.250 s") as caught:
        env.check_command(0, value, 0.25)
    assert caught.value.exit_code == ExitCode.CONTROLLER
    env.check_command(0, 1e300, 0.25)


@pytest.mark.parametrize(("vmax", "bound", "admitted"), [
    (12.0, 12.0, True), (12.0, 12.5, True), (0.5, 12.0, True), (12.0, 11.99, False),
    (0.0, 12.0, False), (-1.0, 12.0, False)])
def test_a_vmax_is_admitted_only_within_what_the_hardware_can_apply(vmax, bound, admitted):
    env = envelope("joints.joint1.vmax=0.5")
    env.admit([bound], "rig.toml")  # the bound the open driver tells; then a vmax changed
    if admitted:
        env.check_vmax(0, vmax, "rig.toml")
        return
    with pytest.raises(ConfigError) as caught:
        env.check_vmax(0, vmax, "rig.toml")
    assert caught.value.file == "rig.toml" and caught.value.key == "joints.joint1.vmax"


def test_admit_keeps_the_hardware_s_bound_and_names_what_sets_it():
    env = envelope()
    env.admit([12.0], "rig.toml", ["rig.supply = 12"])
    assert env.voltage(0, 20.0, math.inf) == 12.0
    with pytest.raises(ConfigError, match=r"13 V is more than the hardware can apply \(12 V: "
                                          r"rig\.supply = 12\)"):
        env.check_vmax(0, 13.0, "rig.toml")
    with pytest.raises(ConfigError, match=r"more than the hardware can apply \(11 V: the "
                                          r"amplifier's supply, or the drive's V_in x max duty"):
        envelope().admit([11.0], "rig.toml")  # no reasons told: what usually sets it


def test_the_max_of_another_command_interface_is_admitted_within_the_driver_s_bound():
    env = position_envelope()
    env.admit([1.5], "arm.toml")
    with pytest.raises(ConfigError) as caught:
        env.admit([1.4], "arm.toml")
    assert caught.value.key == "joints.joint1.actuator.max" and caught.value.file == "arm.toml"
    assert "1.5 rad is more than the driver's joint can take (1.4 rad)" in str(caught.value)
    env.check_vmax(0, 0.5, "arm.toml")  # a max changed at run time, within the bound
    env.check_vmax(0, 1.4, "arm.toml")
    for refused in (0.0, 1.41):
        with pytest.raises(ConfigError):
            env.check_vmax(0, refused, "arm.toml")
