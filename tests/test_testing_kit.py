"""rtloop.testing, the plugin author's kit: it fails, saying what broke, on a kind that breaks
its family's contract (each class below breaks one thing of a kind that passes), and it
passes the demo plugin package's kinds."""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass
from typing import ClassVar

import pytest
from plugins import install, on_sys_path

import rtloop
from rtloop.testing import check_controller, check_driver, check_plant, check_signal

# ---------------------------------------------------------------------------- controllers


@dataclass(frozen=True)
class GainKeys:
    k: float = rtloop.setting(MISSING, "V/rad", ge=0.0, le=100.0)


class Proportional(rtloop.Controller):
    """V = k (reference - q), with an integral of the error as its one signal."""

    kind = "proportional"
    keys = GainKeys
    signal_names = ("integral",)

    @classmethod
    def layout(cls, params):
        return rtloop.ParameterLayout(("k", 1))

    @classmethod
    def encode(cls, params, period):
        return [params.k]

    @classmethod
    def decode(cls, fields):
        return GainKeys(fields["k"][0])

    def _load(self, fields):
        self.k = fields["k"][0]

    def reset(self):
        self.integral = 0.0

    def step(self, reference, position, velocity):
        self.desired = reference
        self.integral += (reference - position) * self.period
        return self.k * (reference - position)

    def signals(self):
        return (self.integral,)


class ForgetsNothing(Proportional):
    kind = "forgets_nothing"

    def reset(self):
        if not hasattr(self, "integral"):
            self.integral = 0.0


class DecodesWrong(Proportional):
    kind = "decodes_wrong"

    @classmethod
    def decode(cls, fields):
        return GainKeys(fields["k"][0] + 1.0)


class ReturnsNone(Proportional):
    kind = "returns_none"

    def step(self, reference, position, velocity):
        super().step(reference, position, velocity)
        return None


class Unregistrable(rtloop.Controller):  # no kind, none of the required methods
    pass


def test_a_controller_that_keeps_the_contract_passes():
    check_controller(Proportional, {"k": 20.0})


@pytest.mark.parametrize("cls, table, words", [
    (ForgetsNothing, {"k": 20.0}, r"after reset\(\) it does not start again as a fresh one"),
    (DecodesWrong, {"k": 20.0}, "the numeric form decodes to"),
    (ReturnsNone, {"k": 20.0}, "step returned None, not a finite number"),
    (Unregistrable, {}, "the controller registry refuses it"),
    (Proportional, {"k": -1.0}, "the table does not parse: rtloop.testing: "
                                "joints.joint1.controller.proportional.k: must be >= 0"),
])
def test_a_controller_that_breaks_it_fails_saying_what(cls, table, words):
    with pytest.raises(AssertionError, match=words):
        check_controller(cls, table)


def test_a_class_a_config_cannot_name_fails():
    class Local(Proportional):
        kind = "local"

    with pytest.raises(AssertionError, match="define it at the top level of a module"):
        check_controller(Local, {"k": 1.0})


# ---------------------------------------------------------------------------- drivers


class Integrator(rtloop.Driver):
    """q' = V: a driver whose device is an integrator, one period a write."""

    kind = "integrator"

    def __init__(self, params, config):
        self.period, self.n = config.run.period, len(config.joints)

    def open(self):
        self.time, self.q = 0.0, [0.0] * self.n

    def read(self):
        return rtloop.Sample(self.time, list(self.q), [0.0] * self.n)

    def write(self, voltages):
        self.q = [q + self.period * v for q, v in zip(self.q, voltages)]
        self.time += self.period


class TimeStands(Integrator):
    kind = "time_stands"

    def write(self, voltages):
        super().write(voltages)
        self.time -= self.period


class ReadsTooMuch(Integrator):
    kind = "reads_too_much"

    def read(self):
        sample = super().read()
        return rtloop.Sample(sample.time, sample.positions * 2, sample.velocities)


class NoBound(Integrator):
    kind = "no_bound"

    def voltage_bounds(self):
        return [0.0] * self.n


def test_a_driver_that_keeps_the_contract_passes():
    check_driver(Integrator)


@pytest.mark.parametrize("cls, words", [
    (TimeStands, "in lockstep each write advances its time by one period"),
    (ReadsTooMuch, "a Sample of 1 finite positions"),
    (NoBound, r"voltage_bounds\(\) gave \[0.0\]"),
])
def test_a_driver_that_breaks_it_fails_saying_what(cls, words):
    with pytest.raises(AssertionError, match=words):
        check_driver(cls)


# ---------------------------------------------------------------------------- plants


@dataclass(frozen=True)
class MassKeys:
    mass: float = rtloop.setting(1.0, "kg", gt=0.0)


class Mass(rtloop.Plant):
    """A mass pushed by 1 N/V, semi-implicit Euler."""

    kind = "mass"
    keys = MassKeys

    def __init__(self, params, h):
        self.params, self.dof = params, 1
        self.reset()

    def reset(self):
        self.positions, self.velocities = [0.0], [0.0]

    def step(self, voltages, h):
        w = self.velocities[0] + h * voltages[0] / self.params.mass
        self.positions, self.velocities = [self.positions[0] + h * w], [w]


class AdvancesTwice(Mass):
    kind = "advances_twice"

    def advance(self, voltages, h, steps):
        return super().advance(voltages, h, 2 * steps)


class KeepsItsState(Mass):
    kind = "keeps_its_state"

    def reset(self):
        if not hasattr(self, "positions"):
            super().reset()


def test_a_plant_that_keeps_the_contract_passes():
    check_plant(Mass, {"mass": 2.0})


@pytest.mark.parametrize("cls, words", [
    (AdvancesTwice, r"advance\(v, h, 10\) is not 10 steps"),
    (KeepsItsState, r"reset\(\) does not go back"),
])
def test_a_plant_that_breaks_it_fails_saying_what(cls, words):
    with pytest.raises(AssertionError, match=words):
        check_plant(cls)


# ---------------------------------------------------------------------------- signals


@dataclass(frozen=True)
class Triangle(rtloop.Signal):
    """A triangle wave between -height and height, of period ``period``."""

    height: float = rtloop.setting(1.0, "the peak")
    period: float = rtloop.setting(2.0, "s", gt=0.0)
    kind: ClassVar[str] = "triangle"

    def value(self, t):
        phase = (t / self.period) % 1.0
        return self.height * (4.0 * phase - 1.0 if phase < 0.5 else 3.0 - 4.0 * phase)

    def bounds(self, horizon=math.inf):
        return -abs(self.height), abs(self.height)

    def encode(self):
        return [self.height, self.period]

    @classmethod
    def decode(cls, numbers):
        if len(numbers) != 2 or not numbers[1] > 0.0:
            raise ValueError("a triangle has 2 numbers, its period > 0")
        return cls(*numbers)


@dataclass(frozen=True)
class NarrowBounds(Triangle):
    kind: ClassVar[str] = "narrow_bounds"

    def bounds(self, horizon=math.inf):
        return -0.5 * self.height, 0.5 * self.height


@dataclass(frozen=True)
class TakesAnything(Triangle):
    kind: ClassVar[str] = "takes_anything"

    @classmethod
    def decode(cls, numbers):
        return cls(*numbers[:2])


def test_a_signal_that_keeps_the_contract_passes():
    check_signal(Triangle, {"height": 0.5})


@pytest.mark.parametrize("cls, words", [
    (NarrowBounds, "is beyond its bounds"),
    (TakesAnything, "decode took one number short: it must raise ValueError"),
])
def test_a_signal_that_breaks_it_fails_saying_what(cls, words):
    with pytest.raises(AssertionError, match=words):
        check_signal(cls, {"height": 0.5})


# ---------------------------------------------------------------------------- the demo plugins


def test_the_demo_plugins_pass_the_kit(tmp_path):
    with on_sys_path(install(tmp_path)):
        from rtloop_demo_plugins import controllers, drivers, plants, signals

        check_controller(controllers.StateFeedback, {"k1": 20.0, "k2": 2.0})
        check_controller(controllers.Faulty, {"fault": "raise", "at": 1e9})
        check_driver(drivers.LoopbackServo)
        check_plant(plants.MassSpringDamper)
        check_signal(signals.Square, {"amplitude": 0.3})
