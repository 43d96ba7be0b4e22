"""The controller interface, enforced: every kind of the controllers' registry
(:data:`rtloop.settings.registry.CONTROLLERS`) is a subclass of :class:`Controller` (one joint's
law) or of :class:`JointsController` (a law across every joint), both of :class:`Parameterised`,
which holds the defaults and the parameter mechanism.

A controller's parameters have two forms:

- the validated *params*, a frozen dataclass made by the kind's ``parse`` from the config table;
- the *numeric form*, a fixed-length list of floats: the params plus every number derived from
  them by design work (the reference model's ZOH, the aleph chain's ZOH, ...). Its layout
  (:class:`ParameterLayout`) is fixed at build time by the controller's structure (the RAC's
  order p), so a run-time change is plain numbers of a known count.

``encode(params, period)`` makes the numeric form (it may call scipy: outside the loop process),
``load_parameters(values)`` takes it at a tick boundary (plain numbers, the state is kept: a
bumpless change), ``parameters()`` gives back the one in use and ``params`` decodes it. The
constructor goes through the same ``encode`` and ``load_parameters``, so what runs from the
first tick and what a change loads are made the same way.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

from rtloop.settings.declare import Section, declared_keys, read_settings
from rtloop.settings.interfaces import VOLTAGE

_BOUNDS = (("gt", operator.gt, ">"), ("ge", operator.ge, ">="), ("lt", operator.lt, "<"),
           ("le", operator.le, "<="))


class ParameterLayout:
    """Named fields of a numeric parameter form, each a fixed count of floats, in order."""

    def __init__(self, *fields: tuple[str, int]) -> None:
        self.fields = fields
        self.size = sum(n for _, n in fields)

    def unpack(self, values: Sequence[float]) -> dict[str, list[float]]:
        """Split ``values`` (of :attr:`size` floats) into a list per field."""
        out, i = {}, 0
        for name, n in self.fields:
            out[name] = list(values[i:i + n])
            i += n
        return out

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ParameterLayout) and self.fields == other.fields

    def __hash__(self) -> int:
        return hash(self.fields)


def choice(options: Sequence[str], code: float, what: str) -> str:
    """A mode encoded as its index in ``options`` (a float of the numeric form)."""
    i = int(code)
    if i != code or not 0 <= i < len(options):
        raise ValueError(f"{what}: mode code {code!r} is not one of 0..{len(options) - 1}")
    return options[i]


class Parameterised:
    """The parameter mechanism every controller shares, per joint (:class:`Controller`) or
    across joints (:class:`JointsController`): the two forms of the module docstring.

    A subclass sets ``kind`` and ``keys``, builds its structure in ``__init__`` before calling
    :meth:`_start`, and implements ``layout``, ``encode``, ``decode``, ``_load`` and ``reset``.
    ``keys`` is the dataclass that declares the kind's table
    (:func:`rtloop.settings.declare.setting`): every load checks a field of the numeric form
    named after a declared key against that key's bounds, so a change record meets the bounds
    the config's parser applies, from the one declaration. ``command_interface`` is what it
    outputs (:mod:`rtloop.settings.interfaces`), checked at load against each joint's actuator:
    a class's default, or per instance (:meth:`output_interface` of its params).

    A kind of one's own (an installed plugin in the entry-point group ``rtloop.controllers``,
    or ``kind = "package.module:Class"`` in the config) is such a subclass: ``kind`` is its
    name and the name of its table (``[joints.<name>.controller.<kind>]``, or
    ``[controller.<kind>]`` for a law across joints); ``parse(s, period)`` (a classmethod; ``s``
    is the whole controller table, whose ``K``, ``K0`` are shared) makes the params, by default
    ``keys`` read from that table; ``tables`` declares its sub-tables, if any, for ``rtloop
    settings``. ``rtloop.testing.check_controller`` runs the contract the built-ins pass. A
    parser, design or constructor that raises is a config error naming the key (exit 2); a
    step that raises or returns a non-finite command ends the run in a safe stop with exit 6;
    one that takes too long is an overrun under ``[run.overrun]``.
    """

    kind: ClassVar[str] = ""
    keys: ClassVar[type | None] = None
    command_interface: str = VOLTAGE
    tables: ClassVar[Mapping[str, type]] = {}
    # what a kind must write itself (the registry refuses a class that does not)
    required: ClassVar[tuple[str, ...]] = ("layout", "encode", "decode", "_load", "reset")

    @classmethod
    def parse(cls, s: Section, period: float) -> Any:
        """The validated params of the controller table ``s``: by default ``keys`` read from
        the kind's own table ``[<s>.<kind>]`` (None without keys), unknown keys refused."""
        table = s.section(cls.kind)
        params = read_settings(cls.keys, table) if cls.keys is not None else None
        table.finish()
        return params

    def _start(self, params: Any, period: float) -> None:
        """Take ``params`` as a change would (encode, then load), then reset."""
        self.period = period
        self.command_interface = self.output_interface(params)
        self.parameter_layout = self.layout(params)
        self.parameter_count = self.parameter_layout.size
        self._values = [0.0] * self.parameter_count
        self.load_parameters(self.encode(params, period))
        self.reset()

    @classmethod
    def output_interface(cls, params: Any) -> str:
        """The command interface a controller of ``params`` outputs (the class's by default;
        a kind whose output is a setting reads it from its params)."""
        return cls.command_interface

    # ---------------------------------------------------------------- the parameter forms

    @classmethod
    def layout(cls, params: Any) -> ParameterLayout:
        """The numeric form's fields for ``params``' structure."""
        raise NotImplementedError

    @classmethod
    def encode(cls, params: Any, period: float) -> list[float]:
        """The numeric form of ``params`` (design work included; may call scipy)."""
        raise NotImplementedError

    @classmethod
    def decode(cls, fields: dict[str, list[float]]) -> Any:
        """The params a numeric form encodes (the inverse of :meth:`encode`)."""
        raise NotImplementedError

    @classmethod
    def structure_change(cls, old: Any, new: Any) -> str | None:
        """Why ``new`` cannot replace ``old`` in a running controller, or None if it can."""
        if cls.output_interface(old) != cls.output_interface(new):
            return "its command interface cannot change while running"
        if cls.layout(old) != cls.layout(new):
            return "its structure cannot change while running"
        return None

    def _load(self, fields: dict[str, list[float]]) -> None:
        """Take the unpacked numeric form; check everything before assigning anything."""
        raise NotImplementedError

    def load_parameters(self, values: Sequence[float]) -> None:
        """Take new parameters (the numeric form) and keep the state: plain numbers only.

        Raises ValueError, leaving the controller as it was, if ``values`` is not a numeric form
        of this controller's layout (wrong count, not finite, a mode code out of range).
        """
        if len(values) != self.parameter_count:
            raise ValueError(f"{self.kind}: {len(values)} parameters given, "
                             f"{self.parameter_count} expected")
        # plain Python floats (a record's view is numpy's): the tick's arithmetic stays plain
        values = values.tolist() if hasattr(values, "tolist") else [float(v) for v in values]
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"{self.kind}: a parameter is not finite")
        fields = self.parameter_layout.unpack(values)
        self._check_bounds(fields)
        self._load(fields)
        self._values[:] = values

    def _check_bounds(self, fields: dict[str, list[float]]) -> None:
        """Each field named after a key of :attr:`keys` within that key's declared bounds (the
        static ones: a bound that depends on the period, such as a cut-off below Nyquist, is
        the config parser's)."""
        declared = declared_keys(self.keys) if self.keys is not None else {}
        for name, numbers in fields.items():
            if name not in declared:
                continue
            bounds = declared[name].metadata["bounds"]
            for key, ok, word in _BOUNDS:
                if key not in bounds:
                    continue
                bad = [v for v in numbers if not ok(v, bounds[key])]
                if bad:
                    raise ValueError(f"{self.kind}: {name} must be {word} {bounds[key]:g} "
                                     f"(got {bad[0]:g})")

    def parameters(self) -> tuple[float, ...]:
        """The numeric form in use."""
        return tuple(self._values)

    @property
    def params(self) -> Any:
        """The params in use, decoded from the numeric form."""
        return self.decode(self.parameter_layout.unpack(self._values))

    def reset(self) -> None:
        raise NotImplementedError


class Controller(Parameterised):
    """One joint's control law: pure computation, no I/O, no clock, no globals.

    - ``step(reference, position, velocity) -> command``: one tick; nu_d and the measured q, q'
      in, the command out in its interface's unit (volts by default), before the loop's
      disturbance and clamp;
    - ``desired``: the desired output yd of the tick just computed;
    - ``signal_names`` and ``signals()``: every internal signal of that tick, for the run log;
    - ``reset()``: back to the state before the first tick (parameters kept);
    - ``clamp_feedback(excess)``: told after the loop's clamp how much it cut off this tick's
      request (0 when none, in the command's unit), for anti-windup; the default ignores it;
    - the parameter forms of the module docstring (:class:`Parameterised`).

    A subclass builds its structure (e.g. p filters) in ``__init__`` before calling
    ``super().__init__``, and implements what :class:`Parameterised` asks and ``step``.
    """

    signal_names: tuple[str, ...] = ()
    required: ClassVar[tuple[str, ...]] = (*Parameterised.required, "step")

    def __init__(self, params: Any, period: float) -> None:
        self.desired = 0.0
        self._start(params, period)

    # ---------------------------------------------------------------- the tick

    def step(self, reference: float, position: float, velocity: float) -> float:
        raise NotImplementedError

    def clamp_feedback(self, excess: float) -> None:
        """The loop's clamp cut ``excess`` off this tick's request (0 when it did not)."""

    def signals(self) -> tuple[float, ...]:
        """The values of :attr:`signal_names` at the last tick."""
        return ()


class JointsController(Parameterised):
    """A control law across every joint of the rig (declared once, ``[controller]``): the
    whole joint vector in, every joint's command out, in the manner of ros2_control's
    ``controller_interface::ControllerInterface`` (command and state interfaces claimed across
    joints, ``update(time, period)``). Pure computation, as :class:`Controller`:

    - ``update(t, references, positions, velocities) -> commands``: one tick at time ``t``
      (the period is the constructor's); each joint's nu_d, q and q' in, each joint's command
      out (a list, in joint order, in :attr:`command_interface`'s unit);
    - ``desired``: each joint's desired output yd of the tick just computed;
    - ``signal_names`` and ``joint_signals(j)``: joint ``j``'s internal signals of that tick,
      for the run log's columns ``<joint>.<signal>``;
    - ``clamp_feedback(excesses)``: what the loop's clamp cut off each joint's request;
    - ``reset()`` and the parameter forms (:class:`Parameterised`): a run-time change loads a
      new numeric form at a tick boundary, the state kept.
    """

    signal_names: tuple[str, ...] = ()
    required: ClassVar[tuple[str, ...]] = (*Parameterised.required, "update")

    def __init__(self, params: Any, period: float, joints: int) -> None:
        self.joints = joints
        self.desired = [0.0] * joints
        self._start(params, period)

    @classmethod
    def joints_problem(cls, params: Any, joints: int) -> tuple[str, str] | None:
        """Why ``params`` cannot drive a rig of ``joints`` joints, as (the key in the
        ``[controller]`` table, the problem), or None if they can."""
        return None

    def update(self, t: float, references: Sequence[float], positions: Sequence[float],
               velocities: Sequence[float]) -> list[float]:
        raise NotImplementedError

    def clamp_feedback(self, excesses: Sequence[float]) -> None:
        """The loop's clamp cut ``excesses[j]`` off joint ``j``'s request this tick."""

    def joint_signals(self, joint: int) -> tuple[float, ...]:
        """The values of :attr:`signal_names` for ``joint`` at the last update."""
        return ()
