"""Kinds that are not what their base class requires, or that fail to build: each must be a
config error naming the key and the file, never a traceback."""

from __future__ import annotations

import rtloop
from rtloop_demo_plugins.controllers import StateFeedback


class NoStep(rtloop.Controller):
    """A controller that writes none of the methods its base class requires."""

    kind = "nostep"


class NotAController:
    """Not a subclass of rtloop.Controller."""

    kind = "not_a_controller"


class Unnamed(StateFeedback):
    """Its kind is its base class's: not a name of its own."""


class ParseFails(StateFeedback):
    kind = "parse_fails"

    @classmethod
    def parse(cls, s, period):
        return 1 / 0


class DesignFails(StateFeedback):
    kind = "design_fails"

    @classmethod
    def encode(cls, params, period):
        raise ValueError("the demo design does not converge")


class BuildFails(StateFeedback):
    kind = "build_fails"

    def __init__(self, params, period):
        raise RuntimeError("the demo controller cannot be built")


class DriverBuildFails(rtloop.Driver):
    kind = "driver_build_fails"

    def __init__(self, params, config):
        raise OSError("the demo servo is not plugged in")

    def read(self):
        raise AssertionError

    def write(self, voltages):
        raise AssertionError


class ReadFails(rtloop.Driver):
    """A driver whose read raises at its third call."""

    kind = "read_fails"

    def __init__(self, params, config):
        self.dof, self.reads, self.written = len(config.joints), 0, []

    def read(self):
        self.reads += 1
        if self.reads > 2:
            raise ConnectionResetError("the demo servo went away")
        return rtloop.Sample(0.005 * self.reads, [0.0] * self.dof, [0.0] * self.dof)

    def write(self, voltages):
        self.written.append(list(voltages))

    def safe_stop(self):
        self.written.append([0.0] * self.dof)
        return None
