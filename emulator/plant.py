"""Plant models, chosen by ``[plant] kind``: ``identified`` (a transfer function), ``arm``, or
``state_space`` (any linear model per joint).

Every plant has ``dof`` joints, ``positions`` and ``velocities`` (rad, rad/s, joint side),
``reset()`` and ``step(voltages, h)``: one fixed physics step of ``h`` seconds with the voltages
held. Fixed steps make a lockstep run bit-for-bit reproducible.

``identified``: the paper's actuator model (62),
``T(s) = (-0.01216 s + 1.91) / (s^2 + 24.15 s + 1.201e-12)`` (volts in, joint angle out), or any
strictly proper transfer function (``num``, ``den``), state space (``A``, ``B``, ``C``), or a
model file written by ``rtloop identify`` (``model = "file.toml"``, relative to the config
file), stepped by its exact zero-order-hold discretisation at the physics step. The payload's
gravity (Section 4.4: 0.25 N m at the arm's end) enters as a voltage-equivalent load
``gravity_voltage * cos(q)`` subtracted from the input; its default, 0.0625 V, is 0.25 N m
times ``R r / Km`` of the default arm motor below.
``joints = n`` (1..16) makes a rig of n identical, independent copies (the cost of a joint:
bench/joints.py).

``advance(voltages, h, steps)`` takes a control period's physics steps in one call, on local
floats (the hot path of a lockstep run), and returns each joint's positions after each step for
the sensor chain's filter; the same operations as ``steps`` calls of ``step``, in the same order.

``state_space``: per joint (``[plant.state_space.joints.<name>]``, the config's joints in its
order), a continuous model of any order up to :data:`MAX_ORDER`, ``A``, ``B``, ``C``, ``D`` or
``num``/``den``, stepped by its exact ZOH discretisation; C's first row is q, its second (if
given) q', else q' is q's exact derivative (:class:`StateSpaceJoint`). Its input is the joint's
command, volts or torque (``input``): a mass-spring-damper ``m q'' + c q' + k q = tau`` is
``A = [[0, 1], [-k/m, -c/m]]``, ``B = [0, 1/m]``, ``C = [[1, 0], [0, 1]]`` with
``input = "torque"``.

``arm``: the electrically driven arm of eqs. (1)-(8) in a vertical plane, 1 link (the paper's
joint, second link released) or the 2-link elbow (coupled D(q), C(q, q'), G(q)), integrated with
RK4. Per joint a permanent-magnet DC motor behind a gear with ``q' = r theta'``
(``r = 1 / gear_reduction``):

    Jm theta'' + Bm theta' + r tau_l = Km i              (2)
    L di/dt + R i = V - Kb theta'                        (3)   (L = 0: the singular limit (7))
    D(q) q'' + C(q, q') q' + G(q) + F(q') = tau_l        (1)

so on the joint side ``(D + Jm / r^2) q'' = Km i / r - Bm q' / r^2 - C q' - G - F``. Friction is
viscous plus Coulomb, the latter smoothed as ``fc tanh(q' / coulomb_velocity)`` so RK4 sees a
smooth right-hand side.

Derivation of the 1-link defaults, so that its linearisation at q' = 0 is T(s) of (62) without
its small right-half-plane zero: in volts (8) reads ``M q'' + N q' + ... = V`` with
``M = R Jm / (Km r) + R r D / Km`` and ``N = R Bm / (Km r) + Kb / r``. T(s) asks
``1 / M = 1.91`` and ``N / M = 24.15``, i.e. M = 0.52356 V s^2/rad and N = 12.644 V s/rad.
With R = 3 ohm, Km = Kb = 0.1 N m/A, gear_reduction = 120 and the payload of Section 4.4 as a
point mass of 0.2953 kg at 0.0863 m (gravity 0.25 N m, inertia 0.0022 kg m^2, link mass lumped
into the motor's identified inertia): ``Kb / r = 12``, so ``Bm = 0.644 Km r / R = 1.7888e-4`` and
``Jm = (M - R r D / Km) Km r / R = 1.4528e-4 kg m^2``. :func:`linearise_one_link` checks it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from rtloop import lti
from rtloop.errors import ConfigError
from rtloop.settings.declare import Section, read_setting, read_settings, setting
from rtloop.settings.registry import PLANTS

GRAVITY = 9.81


class Plant:
    """Interface of every plant: ``dof``, ``positions``, ``velocities``, reset, step.

    Every plant takes volts. One whose joints' motors it models (the arm) takes each joint's
    motor torque too (:meth:`advance_torques`), which an emulated drive's current loop, and the
    velocity and position loops around it, drive (:class:`emulator.drive.Drive`):
    :attr:`command_interfaces` says which a drive can emulate on it.

    A plant kind of one's own (an installed plugin in the entry-point group ``rtloop.plants``,
    or ``kind = "package.module:Class"``; resolved by :data:`rtloop.settings.registry.PLANTS`
    in the run's process and in an emulator's alike) is a subclass that provides:

    - ``kind``: its name, the name of its table ``[plant.<kind>]``;
    - ``keys``: the frozen dataclass declaring that table's keys with
      :func:`rtloop.settings.declare.setting` (``rtloop settings`` prints it), or None;
      ``tables``: its sub-tables' declarations by name, if any;
    - ``parse(s) -> params`` (a classmethod): ``s`` is ``[plant.<kind>]``; the default reads
      ``keys`` from it and rejects unknown keys. The params say the joint count as ``dof``
      (an int, 1 to :data:`MAX_JOINTS`; 1 when they have no ``dof``);
    - ``__init__(params, h)``: ``h`` is the fixed physics step (s); ``dof``, ``positions``
      and ``velocities`` (lists of ``dof`` floats: rad, rad/s, joint side) set;
    - ``reset()`` and ``step(voltages, h)`` (required): one physics step with the voltages
      held; deterministic, so that a lockstep run is reproducible to the bit. ``advance``
      has a default made of ``step``.

    ``rtloop.testing.check_plant`` runs the contract the built-ins pass on a kind. A parser or
    constructor that raises is a config error naming the key (exit 2).
    """

    kind: ClassVar[str] = ""
    keys: ClassVar[type | None] = None
    tables: ClassVar[Mapping[str, type]] = {}
    required: ClassVar[tuple[str, ...]] = ("reset", "step")  # what a kind must write itself
    dof: int
    positions: list[float]
    velocities: list[float]
    #: The command interfaces (:mod:`rtloop.settings.interfaces`) a drive can emulate on it.
    command_interfaces: tuple[str, ...] = ("voltage",)

    @classmethod
    def parse(cls, s: Section) -> Any:
        """The validated params of ``[plant.<kind>]`` (``s``): ``keys`` read from it."""
        params = read_settings(cls.keys, s) if cls.keys is not None else None
        s.finish()
        return params

    def reset(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def step(self, voltages: Sequence[float], h: float) -> None:  # pragma: no cover
        raise NotImplementedError

    def advance(self, voltages: Sequence[float], h: float, steps: int) -> list[list[float]]:
        """``steps`` calls of :meth:`step` with the voltages held (one control period); returns
        each joint's positions after each step (``paths[j][k]``), which the sensor chain's
        filter integrates (:meth:`emulator.sensors.SensorChain.advance`)."""
        paths: list[list[float]] = [[] for _ in range(self.dof)]
        for _ in range(steps):
            self.step(voltages, h)
            for path, q in zip(paths, self.positions):
                path.append(q)
        return paths

    def advance_torques(self, inputs: Sequence[float], torque: Sequence[bool], h: float,
                        steps: int) -> list[list[float]]:
        """As :meth:`advance`, where joint ``j`` takes ``inputs[j]`` as its motor's torque on
        the joint side (N m, an ideal current loop) if ``torque[j]``, else as volts."""
        raise NotImplementedError(f"{type(self).__name__} takes volts only")

    def torque_constants(self) -> list[float]:
        """Per joint, the motor torque on the joint side per ampere (N m/A: ``Km / r``)."""
        raise NotImplementedError(f"{type(self).__name__} models no motor")

    def rest_inertias(self) -> list[float]:
        """Per joint, the inertia a drive's velocity loop is tuned on (kg m^2, joint side)."""
        raise NotImplementedError(f"{type(self).__name__} models no motor")

    def mechanical_damping(self) -> list[float]:
        """Per joint, the viscous damping without the back EMF (N m s/rad, joint side)."""
        raise NotImplementedError(f"{type(self).__name__} models no motor")


# ---------------------------------------------------------------------------- identified


# of an identified plant: far beyond any actuator model (rtloop.identify.estimator's too)
MAX_ORDER = 20
MAX_JOINTS = 16  # identical independent copies of T(s) in one rig (the daq card wires 8)


@dataclass(frozen=True)
class IdentifiedParams:
    """``[plant.identified]``: a strictly proper transfer function T(s), volts -> rad (``num``,
    ``den``; or a ``model`` file; or the state-space form ``A``, ``B``, ``C``), a gravity load
    in volts, and the number of joints. ``num`` and ``den`` are the T(s) simulated, whichever
    form gave it."""

    num: tuple[float, ...] = setting((-0.01216, 1.91), "T(s)'s numerator, highest power first "
                                                       "(eq. (62))", min_length=1)
    den: tuple[float, ...] = setting((1.0, 24.15, 1.201e-12), "its denominator, at most "
                                     f"{MAX_ORDER + 1} coefficients", min_length=2)
    gravity_voltage: float = setting(0.0625, "V: the payload's gravity, gravity_voltage cos(q) "
                                             "less at the input")
    initial_position: float = setting(0.0, "rad: q at the start")
    joints: int = setting(1, "identical, independent copies of T(s): a rig of n joints",
                          ge=1, le=MAX_JOINTS)
    model: str | None = setting(None, "a model file rtloop identify wrote, in place of num and "
                                      "den; relative: to the config's directory")
    A: tuple[tuple[float, ...], ...] | None = setting(
        None, "n x n, as rows: x' = A x + B V, q = C x, in place of num and den")
    B: tuple[float, ...] | None = setting(None, "n: the state-space form's input vector")
    C: tuple[float, ...] | None = setting(None, "n: its output vector")

    @property
    def dof(self) -> int:
        return self.joints


@dataclass(frozen=True)
class _MatrixRow:
    """One row of ``A``, read as a table of its own so that an error names ``A[i]``."""

    row: tuple[float, ...] = setting(dataclasses.MISSING, "a row of A")


def parse_identified(s: Section) -> IdentifiedParams:
    model, a, b, c = None, None, None, None
    if s.has("model"):  # a model file written by `rtloop identify` (rtloop/identify/estimator.py)
        model = read_setting(IdentifiedParams, s, "model")
        num, den = _read_model_file(s, model)
    elif s.has("A"):
        num, den, a, b, c = _read_state_space(s)
    else:
        num = list(read_setting(IdentifiedParams, s, "num"))
        den = list(read_setting(IdentifiedParams, s, "den"))
    if len(den) > MAX_ORDER + 1:  # bounds the plant's state (and scipy's work on it)
        raise s.error("den", f"has {len(den)} coefficients; at most {MAX_ORDER + 1}")
    if den[0] == 0.0:
        raise s.error("den", "leading coefficient must not be 0")
    while len(num) > 1 and num[0] == 0.0:
        num = num[1:]
    if len(num) >= len(den):
        raise s.error("num", "the transfer function must be strictly proper "
                             "(fewer numerator than denominator coefficients)")
    params = read_settings(IdentifiedParams, s, num=tuple(num), den=tuple(den), model=model,
                           A=a, B=b, C=c)
    s.finish()
    return params


def _read_model_file(s: Section, name: str) -> tuple[list[float], list[float]]:
    """``model = "file.toml"`` (relative to the config file): its validated continuous T(s).

    It takes the place of ``num`` and ``den`` (left unread), so that
    ``--set plant.identified.model=...`` switches a config such as step.toml to it."""
    from pathlib import Path

    from rtloop.settings.model_file import read_model

    s.ignore("num", "den")
    path = Path(name)
    if not path.is_absolute():
        path = Path(s.file).parent / path
    model = read_model(path)  # a ConfigError names the model file and its key
    return list(model.num), list(model.den)


def _read_state_space(s: Section) -> tuple[list[float], list[float], tuple[tuple[float, ...], ...],
                                           tuple[float, ...], tuple[float, ...]]:
    """``A`` (n x n), ``B`` (n), ``C`` (n) of ``x' = A x + B V, q = C x``: converted to T(s)
    with scipy (single input, single output, D = 0). It takes the place of ``num``/``den``;
    returns T(s) and the three as read."""
    s.ignore("num", "den")
    raw = s.raw("A")
    if not (isinstance(raw, list) and raw and all(isinstance(r, list) for r in raw)):
        raise s.error("A", "must be an array of rows, e.g. [[0, 1], [0, -24.15]]")
    n = len(raw)
    if n > MAX_ORDER:
        raise s.error("A", f"is {n} x {n}; at most {MAX_ORDER} x {MAX_ORDER}")
    rows = tuple(read_setting(_MatrixRow, Section({"row": r}, s.file, s.key(f"A[{i}]")), "row",
                              length=n) for i, r in enumerate(raw))
    b, c = (_required_vector(s, name, n) for name in ("B", "C"))
    from scipy import signal  # here: this form only (scipy.signal costs 1-2 s to import)

    num, den = signal.ss2tf(np.array(rows), np.array(b)[:, None], np.array([c]),
                            np.zeros((1, 1)))
    num = [float(v) for v in np.trim_zeros(np.round(num[0], 15), "f")] or [0.0]
    if not any(num):
        raise s.error("C", "the output does not see the state: C (sI - A)^-1 B is 0")
    return num, [float(v) for v in den], rows, b, c


def _required_vector(s: Section, name: str, n: int) -> tuple[float, ...]:
    """``B`` or ``C``: optional keys of ``[plant.identified]``, but the state-space form needs
    both, of ``n`` elements."""
    if not s.has(name):
        raise s.error(name, "missing (required)")
    return read_setting(IdentifiedParams, s, name, length=n)


class IdentifiedPlant(Plant):
    """``T(s)`` in controllable canonical form, stepped by its exact ZOH at the physics step.

    The output is the joint angle; the velocity is its exact derivative ``C (A x + B u)`` (a
    tacho on the same shaft), which the relative-degree-1 zero of (62) makes depend on u.
    With ``joints = n``, n identical independent copies, each with its own state and input.
    """

    kind = "identified"
    keys = IdentifiedParams
    parse = staticmethod(parse_identified)

    def __init__(self, params: IdentifiedParams, h: float) -> None:
        self.params = params
        self.dof = params.joints
        a, b, c, _ = lti.tf2ss(params.num, params.den)
        self._a, self._b, self._c = a, b, c
        ad, bd = lti.zoh(a, b, h)
        self.h = h
        self._ad = [[float(v) for v in row] for row in ad]
        self._bd = [float(v) for v in bd[:, 0]]
        self._c_row = [float(v) for v in c[0]]
        self._ca = [float(v) for v in (c @ a)[0]]
        self._cb = float((c @ b)[0, 0])
        # The paper's second-order T(s): its coefficients in one tuple, for advance()'s loop.
        self._second_order = (*self._ad[0], *self._ad[1], *self._bd, *self._c_row, *self._ca,
                              self._cb) if len(self._bd) == 2 else None
        self._x0 = self._rest_state(params.initial_position)
        self.reset()

    def _rest_state(self, position: float) -> list[float]:
        if position == 0.0:
            return [0.0] * len(self._bd)
        # At rest x' = A x = 0 and C x = position: least-squares on [A; C] x = [0; position].
        n = self._a.shape[0]
        lhs = np.vstack([self._a, self._c])
        rhs = np.concatenate([np.zeros(n), [position]])
        x, *_ = np.linalg.lstsq(lhs, rhs, rcond=None)
        return [float(v) for v in x]

    def reset(self) -> None:
        n = self.dof
        self.states = [list(self._x0) for _ in range(n)]
        self.inputs = [0.0] * n
        self.positions = [self.output(self._x0)] * n
        self.velocities = [self._velocity(self._x0, 0.0)] * n

    @property
    def state(self) -> list[float]:
        """Joint 0's state (the 1-joint plant's)."""
        return self.states[0]

    def output(self, state: Sequence[float]) -> float:
        return sum(c * x for c, x in zip(self._c_row, state))

    def _velocity(self, state: Sequence[float], u: float) -> float:
        return sum(c * x for c, x in zip(self._ca, state)) + self._cb * u

    def step(self, voltages: Sequence[float], h: float) -> None:
        self.advance(voltages, h, 1)

    def advance(self, voltages: Sequence[float], h: float, steps: int) -> list[list[float]]:
        """``steps`` exact ZOH steps per joint, on local floats (the hot path of a lockstep
        run): each joint's positions after each step, as :meth:`Plant.advance`."""
        if h != self.h:
            raise ValueError(f"IdentifiedPlant was discretised at h = {self.h}, not {h}")
        if self._second_order is None:
            return self._advance_any_order(voltages, steps)
        # The paper's second-order T(s), unrolled: the same operations in the same order.
        a11, a12, a21, a22, b1, b2, c0, c1, d0, d1, cb = self._second_order
        gravity, cos = self.params.gravity_voltage, math.cos
        positions, velocities, states, inputs = (self.positions, self.velocities, self.states,
                                                 self.inputs)
        paths = []
        for j in range(self.dof):
            q, v = positions[j], voltages[j]
            x0, x1 = states[j]
            path = []
            for _ in range(steps):
                u = v - gravity * cos(q)
                x0, x1 = a11 * x0 + a12 * x1 + b1 * u, a21 * x0 + a22 * x1 + b2 * u
                q = c0 * x0 + c1 * x1
                path.append(q)
            states[j], inputs[j] = [x0, x1], u
            positions[j], velocities[j] = q, d0 * x0 + d1 * x1 + cb * u
            paths.append(path)
        return paths

    def _advance_any_order(self, voltages: Sequence[float], steps: int) -> list[list[float]]:
        """:meth:`advance` for any order: the ZOH step as a matrix-vector product each step."""
        gravity, cos = self.params.gravity_voltage, math.cos
        positions, velocities, states, inputs = (self.positions, self.velocities, self.states,
                                                 self.inputs)
        paths = []
        for j in range(self.dof):
            q, x, v = positions[j], states[j], voltages[j]
            path = []
            for _ in range(steps):
                u = v - gravity * cos(q)
                x = [sum(a * xi for a, xi in zip(row, x)) + bk * u
                     for row, bk in zip(self._ad, self._bd)]
                q = self.output(x)
                path.append(q)
            states[j], inputs[j] = x, u
            positions[j], velocities[j] = q, self._velocity(x, u)
            paths.append(path)
        return paths

    @property
    def input(self) -> float:
        """Joint 0's last input to T(s) (the voltage less the gravity load)."""
        return self.inputs[0]


# ---------------------------------------------------------------------------- state space

# the largest |coefficient| of a state-space joint: far beyond any physical model, and small
# enough that x' = A x + B u stays within a float for any state the loop can see
MAX_COEFFICIENT = 1e12
STATE_SPACE_INPUTS = ("voltage", "torque")


@dataclass(frozen=True)
class StateSpaceJoint:
    """``[plant.state_space.joints.<name>]``: one joint's continuous linear model of any order
    n (1..MAX_ORDER), ``x' = A x + B u`` with u the joint's command, as ``A``, ``B``, ``C``,
    ``D``, or as a strictly proper transfer function ``num``/``den`` (u -> q).

    The outputs: ``C``'s first row (plus ``D``'s first element times u) is the position q; a
    second row, with ``D``'s second element, is the velocity q'. With one row (or a transfer
    function), q' is q's exact derivative ``C A x + C B u``, which asks ``D = 0`` (a step of u
    would make a jump of q)."""

    A: tuple[tuple[float, ...], ...] | None = setting(
        None, "n x n, as rows: x' = A x + B u (n at most 20)")
    B: tuple[float, ...] | None = setting(None, "n: the input column, as n numbers",
                                          ge=-MAX_COEFFICIENT, le=MAX_COEFFICIENT)
    C: tuple[tuple[float, ...], ...] | None = setting(
        None, "as rows of n: [q's row] or [q's row, q''s row]")
    D: tuple[float, ...] | None = setting(None, "one per row of C: u's direct part of the "
                                                "output; unset: 0",
                                          ge=-MAX_COEFFICIENT, le=MAX_COEFFICIENT)
    num: tuple[float, ...] | None = setting(None, "T(s) = q / u's numerator, highest power "
                                                  "first, in place of A, B, C, D",
                                            min_length=1, ge=-MAX_COEFFICIENT,
                                            le=MAX_COEFFICIENT)
    den: tuple[float, ...] | None = setting(None, "its denominator, at most 21 coefficients",
                                            min_length=2, ge=-MAX_COEFFICIENT,
                                            le=MAX_COEFFICIENT)


@dataclass(frozen=True)
class StateSpaceModel:
    """One joint's validated model: the matrices as arrays, and whether C gives q' itself."""

    a: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]
    c: tuple[tuple[float, ...], ...]
    d: tuple[float, ...]

    @property
    def order(self) -> int:
        return len(self.b)


@dataclass(frozen=True)
class StateSpaceParams:
    """``[plant.state_space]``: what every joint's input u is (``input``), and one table per
    joint, ``[plant.state_space.joints.<name>]`` (:class:`StateSpaceJoint`), named and ordered
    as the config's ``[joints.<name>]``."""

    input: str = setting("voltage", "what u is: voltage (V) or torque (N m, joint side, an "
                                    "ideal current loop); the joints' actuators take it",
                         choices=STATE_SPACE_INPUTS)
    names: tuple[str, ...] = ()
    models: tuple[StateSpaceModel, ...] = ()

    @property
    def dof(self) -> int:
        return len(self.models)

    @property
    def command_interfaces(self) -> tuple[str, ...]:
        return (self.input,)


@dataclass(frozen=True)
class _CoefficientRow:
    """One row of a state-space joint's ``A`` or ``C``, read as a table of its own."""

    row: tuple[float, ...] = setting(dataclasses.MISSING, "a row of the matrix",
                                     ge=-MAX_COEFFICIENT, le=MAX_COEFFICIENT)


def _read_rows(s: Section, name: str, columns: int) -> tuple[tuple[float, ...], ...]:
    """``name`` of ``s``: an array of rows of ``columns`` finite numbers each, every one within
    +-MAX_COEFFICIENT; an error names the row (``A[1]``) or the element (``A[1][0]``)."""
    raw = s.raw(name)
    if not (isinstance(raw, list) and raw and all(isinstance(r, list) for r in raw)):
        raise s.error(name, "must be an array of rows, e.g. [[0, 1], [-4, -0.5]]")
    rows = []
    for i, row in enumerate(raw):
        key = s.key(f"{name}[{i}]")
        try:
            rows.append(read_setting(_CoefficientRow, Section({"row": row}, s.file, key), "row",
                                     length=columns))
        except ConfigError as e:  # "A[1].row[0]" is A[1][0] in the file
            raise ConfigError(e.file, key + e.key[len(key) + len(".row"):], e.problem) from None
    return tuple(rows)


def _parse_state_space_joint(s: Section) -> StateSpaceModel:
    """One joint's table: A, B, C (D) or num/den, validated, as a :class:`StateSpaceModel`."""
    if s.has("num") or s.has("den"):
        for name in ("A", "B", "C", "D"):
            if s.has(name):
                raise s.error(name, "a joint's model is A, B, C, D or num, den, not both")
        num = read_setting(StateSpaceJoint, s, "num")
        den = read_setting(StateSpaceJoint, s, "den")
        if num is None or den is None:
            raise s.error("den" if den is None else "num", "missing (required with "
                          f"{'num' if den is None else 'den'})")
        if len(den) > MAX_ORDER + 1:
            raise s.error("den", f"has {len(den)} coefficients; at most {MAX_ORDER + 1}")
        if den[0] == 0.0:
            raise s.error("den", "leading coefficient must not be 0")
        num = tuple(np.trim_zeros(np.array(num), "f")) or (0.0,)
        if len(num) >= len(den):
            raise s.error("num", "the transfer function must be strictly proper (fewer "
                                 "numerator than denominator coefficients)")
        if not any(num):
            raise s.error("num", "is 0: the joint would never move")
        ta, tb, tc, _ = lti.tf2ss(num, den)
        s.finish()
        return StateSpaceModel(tuple(tuple(float(v) for v in row) for row in ta),
                               tuple(float(v) for v in tb[:, 0]),
                               (tuple(float(v) for v in tc[0]),), (0.0,))
    if not s.has("A"):
        raise s.error("A", "missing (a joint's model is A, B, C, D or num, den)")
    raw = s.raw("A")
    n = len(raw) if isinstance(raw, list) else 0
    if n > MAX_ORDER:
        raise s.error("A", f"is {n} x {n}; at most {MAX_ORDER} x {MAX_ORDER}")
    a = _read_rows(s, "A", n)
    if not s.has("B"):
        raise s.error("B", "missing (required with A)")
    b = read_setting(StateSpaceJoint, s, "B", length=n)
    if not s.has("C"):
        raise s.error("C", "missing (required with A)")
    c = _read_rows(s, "C", n)
    if len(c) > 2:
        raise s.error("C", f"has {len(c)} rows; one (q) or two (q, q')")
    d = read_setting(StateSpaceJoint, s, "D", length=len(c)) or (0.0,) * len(c)
    if len(c) == 1 and d[0] != 0.0:
        raise s.error("D", "must be 0 when C gives q only (q' is then q's derivative, and u's "
                           "direct part would make q jump): give q''s row in C")
    am, bm, c0 = np.array(a), np.array(b), np.array(c[0])
    # u reaches q: some Markov parameter C A^k B (k < n), or D, is not 0
    markov, x = [], bm
    for _ in range(n):
        markov.append(float(c0 @ x))
        x = am @ x
    if d[0] == 0.0 and not any(markov):
        raise s.error("C", "q does not see the input: C[0] (sI - A)^-1 B is 0")
    s.finish()
    return StateSpaceModel(a, b, c, d)


def parse_state_space(s: Section) -> StateSpaceParams:
    joints = s.section("joints", required=True)
    names, models = [], []
    for name, js in joints.tables():
        names.append(name)
        models.append(_parse_state_space_joint(js))
    if not names:
        raise joints.error("", "needs at least one [plant.state_space.joints.<name>] table")
    if len(names) > MAX_JOINTS:
        raise joints.error("", f"has {len(names)} joints; at most {MAX_JOINTS}")
    params = read_settings(StateSpaceParams, s, names=tuple(names), models=tuple(models))
    s.finish()
    return params


class StateSpacePlant(Plant):
    """Each joint's :class:`StateSpaceModel`, stepped by its exact zero-order-hold
    discretisation at the physics step (:func:`rtloop.lti.zoh`: scipy's ``cont2discrete``,
    ``zoh``); u is the joint's command, volts or its motor's torque (``[plant.state_space]
    input``), as read."""

    kind = "state_space"
    keys = StateSpaceParams
    parse = staticmethod(parse_state_space)
    tables = {"joints.NAME": StateSpaceJoint}

    def __init__(self, params: StateSpaceParams, h: float) -> None:
        self.params, self.h = params, h
        self.dof = params.dof
        self.command_interfaces = params.command_interfaces
        # per joint: (Ad rows, Bd, q's row, q's d, q''s row, q''s d), on plain floats
        self._joints: list[tuple[list[list[float]], list[float], list[float], float,
                                 list[float], float]] = []
        for model in params.models:
            a, b = np.array(model.a), np.array(model.b)[:, None]
            c, d = np.array(model.c), np.array(model.d)[:, None]
            ad, bd = lti.zoh(a, b, h)
            if not (np.all(np.isfinite(ad)) and np.all(np.isfinite(bd))):
                raise ValueError(f"the model's exact step at h = {h:g} s overflows")
            if len(model.c) == 2:
                velocity, dv = [float(v) for v in c[1]], float(d[1, 0])
            else:  # q's exact derivative C A x + C B u
                velocity, dv = [float(v) for v in (c[:1] @ a)[0]], float((c[:1] @ b)[0, 0])
            self._joints.append(([[float(v) for v in row] for row in ad],
                                 [float(v) for v in bd[:, 0]], [float(v) for v in c[0]],
                                 float(d[0, 0]), velocity, dv))
        self.reset()

    def reset(self) -> None:
        self.states = [[0.0] * m.order for m in self.params.models]
        self.positions = [0.0] * self.dof
        self.velocities = [0.0] * self.dof

    def step(self, voltages: Sequence[float], h: float) -> None:
        self.advance(voltages, h, 1)

    def advance(self, voltages: Sequence[float], h: float, steps: int) -> list[list[float]]:
        """``steps`` exact ZOH steps per joint with u held, on local floats; each joint's
        positions after each step (:meth:`Plant.advance`)."""
        if h != self.h:
            raise ValueError(f"StateSpacePlant was discretised at h = {self.h}, not {h}")
        paths = []
        for j, (ad, bd, cq, dq, cv, dv) in enumerate(self._joints):
            x, u = self.states[j], voltages[j]
            path = []
            q = self.positions[j]
            for _ in range(steps):
                x = [sum(a * xi for a, xi in zip(row, x)) + bk * u for row, bk in zip(ad, bd)]
                q = sum(c * xi for c, xi in zip(cq, x)) + dq * u
                path.append(q)
            self.states[j] = x
            self.positions[j] = q
            self.velocities[j] = sum(c * xi for c, xi in zip(cv, x)) + dv * u
            paths.append(path)
        return paths

    def advance_torques(self, inputs: Sequence[float], torque: Sequence[bool], h: float,
                        steps: int) -> list[list[float]]:
        """A torque-input model (``input = "torque"``) takes each joint's torque as its u."""
        if self.params.input != "torque" or not all(torque):
            raise NotImplementedError("this state-space plant takes "
                                      f"{self.params.input} only")
        return self.advance(inputs, h, steps)


# ---------------------------------------------------------------------------- arm


@dataclass(frozen=True)
class ArmParams:
    """``[plant.arm]``: per-joint motor and link parameters, one value per link (SI units,
    joint side unless named rotor_). The defaults are the 1-link arm's (the paper's joint, see
    the module's derivation); with ``links = 2`` each per-link default is repeated, but those
    of :data:`TWO_LINK_DEFAULTS` (an elbow arm's links and payload)."""

    links: int = setting(1, "1: the paper's joint; 2: the elbow arm (coupled D(q), C, G)",
                         ge=1, le=2)
    resistance: tuple[float, ...] = setting((3.0,), "ohm, R of (3); each array: one value per "
                                                    "link", gt=0.0)
    inductance: tuple[float, ...] = setting((0.0,), "H, L of (3); 0: the singular limit (7) "
                                                    "(on every joint or none)", ge=0.0)
    torque_constant: tuple[float, ...] = setting((0.1,), "N m/A, Km of (2)", gt=0.0)
    back_emf_constant: tuple[float, ...] = setting((0.1,), "V s/rad, Kb of (3)", gt=0.0)
    rotor_inertia: tuple[float, ...] = setting((1.452807e-4,), "kg m^2, Jm of (2)", gt=0.0)
    rotor_damping: tuple[float, ...] = setting((1.788830e-4,), "N m s/rad, Bm of (2)", ge=0.0)
    gear_reduction: tuple[float, ...] = setting((120.0,), "1 / r: theta' = q' / r", gt=0.0)
    link_mass: tuple[float, ...] = setting((0.0,), "kg", ge=0.0)
    link_length: tuple[float, ...] = setting((0.0863,), "m", gt=0.0)
    link_com: tuple[float, ...] = setting((0.0431,), "m from the joint to the link's centre of "
                                                     "mass", ge=0.0)
    link_inertia: tuple[float, ...] = setting((0.0,), "kg m^2 about the centre of mass", ge=0.0)
    viscous_friction: tuple[float, ...] = setting((0.0,), "N m s/rad", ge=0.0)
    coulomb_friction: tuple[float, ...] = setting((0.0,), "N m, smoothed: fc tanh(q' / "
                                                          "coulomb_velocity)", ge=0.0)
    initial_position: tuple[float, ...] = setting((0.0,), "rad: q at the start")
    payload_mass: float = setting(0.2953, "kg, a point mass at the last link's end (Section "
                                          "4.4)", ge=0.0)
    coulomb_velocity: float = setting(1e-3, "rad/s, the smoothing of the Coulomb friction",
                                      gt=0.0)
    gravity: float = setting(GRAVITY, "m/s^2", ge=0.0)

    @property
    def dof(self) -> int:
        return self.links


# The 2-link elbow arm's defaults where they are not the 1-link ones repeated.
TWO_LINK_DEFAULTS: dict[str, object] = {
    "link_mass": (0.5, 0.3), "link_length": (0.3, 0.25), "link_com": (0.15, 0.125),
    "link_inertia": (3.75e-3, 1.5625e-3), "payload_mass": 0.1,
}


def parse_arm(s: Section) -> ArmParams:
    links = read_setting(ArmParams, s, "links")
    adjust: dict[str, dict[str, object]] = {}
    for f in dataclasses.fields(ArmParams):
        if isinstance(f.default, tuple):  # one value per link
            adjust[f.name] = {"length": links, "default": f.default * links}
    if links == 2:
        for name, default in TWO_LINK_DEFAULTS.items():
            adjust.setdefault(name, {})["default"] = default
    params = read_settings(ArmParams, s, adjust, links=links)
    s.finish()
    return params


def with_payload(mass: float, com: float, inertia: float, length: float,
                  payload: float) -> tuple[float, float, float]:
    """The last link with a point payload at its end: combined mass, centre, inertia."""
    total = mass + payload
    if total == 0.0:
        return 0.0, com, inertia
    c = (mass * com + payload * length) / total
    i = inertia + mass * (com - c) ** 2 + payload * (length - c) ** 2
    return total, c, i


class ArmPlant(Plant):
    """Eqs. (1)-(8), 1 or 2 links, RK4; state q, q' (and the currents when L > 0). A joint
    driven in torque (:meth:`advance_torques`) has the current its motor's torque needs,
    whatever its winding's voltage: the current loop of its drive, taken as ideal."""

    command_interfaces = ("voltage", "current", "torque", "velocity", "position")

    kind = "arm"
    keys = ArmParams
    parse = staticmethod(parse_arm)

    def __init__(self, params: ArmParams, h: float) -> None:
        self.params = params
        self.dof = n = params.links
        self.h = h
        masses, coms, inertias = (list(params.link_mass), list(params.link_com),
                                  list(params.link_inertia))
        masses[-1], coms[-1], inertias[-1] = with_payload(
            masses[-1], coms[-1], inertias[-1], params.link_length[-1], params.payload_mass)
        self._m, self._lc, self._i = masses, coms, inertias
        self._r = [1.0 / g for g in params.gear_reduction]
        # Reflected rotor inertia and damping on the joint side: Jm / r^2, Bm / r^2.
        self._jr = [jm / r**2 for jm, r in zip(params.rotor_inertia, self._r)]
        self._br = [bm / r**2 for bm, r in zip(params.rotor_damping, self._r)]
        self._electrical = any(L > 0.0 for L in params.inductance)
        if self._electrical and not all(L > 0.0 for L in params.inductance):
            raise ValueError("arm: inductance must be > 0 on every joint or on none")
        self._n = n
        # L = 0 (the paper's model): the dynamics in closed form per step, plain floats.
        self._fast = None if self._electrical else (self._step_one_link if n == 1
                                                    else self._step_two_link)
        self._precompute()
        self.reset()

    def _precompute(self) -> None:
        """The constants of the closed-form L = 0 dynamics: with ``i = (V - Kb q'/r) / R``,
        joint j's motor torque is ``km_r V / R - (km_r kb_r / R + Bm/r^2 + b) q'`` minus its
        Coulomb friction, ``km_r = Km / r`` and ``kb_r = Kb / r``."""
        p = self.params
        self._kb_r = [kb / r for kb, r in zip(p.back_emf_constant, self._r)]
        self._drive = [km / r / res for km, r, res in
                       zip(p.torque_constant, self._r, p.resistance)]
        self._damping = [km / r * kbr / res + br + b for km, r, kbr, res, br, b in
                         zip(p.torque_constant, self._r, self._kb_r, p.resistance, self._br,
                             p.viscous_friction)]
        # Driven in torque: the rotor's and the joint's viscous damping, no back EMF (the
        # current loop overcomes it); the current per N m on the joint side, r / Km.
        self._mechanical = [br + b for br, b in zip(self._br, p.viscous_friction)]
        self._amps_per_torque = [r / km for r, km in zip(self._r, p.torque_constant)]
        m, lc, inertia, g = self._m, self._lc, self._i, p.gravity
        if self._n == 1:
            self._inv_d11 = 1.0 / (m[0] * lc[0] ** 2 + inertia[0] + self._jr[0])
            self._g1 = m[0] * g * lc[0]
            return
        l1 = p.link_length[0]
        self._d11_0 = m[0] * lc[0] ** 2 + m[1] * (l1**2 + lc[1] ** 2) + inertia[0] \
            + inertia[1] + self._jr[0]
        self._d11_c = 2.0 * m[1] * l1 * lc[1]
        self._d12_0, self._d12_c = m[1] * lc[1] ** 2 + inertia[1], m[1] * l1 * lc[1]
        self._d22 = m[1] * lc[1] ** 2 + inertia[1] + self._jr[1]
        self._hc = m[1] * l1 * lc[1]
        self._g1a, self._g12 = (m[0] * lc[0] + m[1] * l1) * g, m[1] * lc[1] * g

    def reset(self) -> None:
        n = self._n
        self.positions = list(self.params.initial_position)
        self.velocities = [0.0] * n
        self.currents = [0.0] * n

    # Dynamics ----------------------------------------------------------------------------

    def currents_static(self, voltages: Sequence[float], qd: Sequence[float]) -> list[float]:
        """L = 0: ``i = (V - Kb theta') / R`` with ``theta' = q' / r``."""
        p = self.params
        return [(v - kb * w / r) / res for v, kb, w, r, res in
                zip(voltages, p.back_emf_constant, qd, self._r, p.resistance)]

    def accelerations(self, q: Sequence[float], qd: Sequence[float],
                      currents: Sequence[float]) -> list[float]:
        """Joint accelerations from ``(D + Jm/r^2) q'' = Km i / r - Bm q'/r^2 - C q' - G - F``."""
        p = self.params
        g = p.gravity
        torque = [km * i / r - br * w - b * w - fc * math.tanh(w / p.coulomb_velocity)
                  for km, i, r, br, w, b, fc in zip(p.torque_constant, currents, self._r,
                                                    self._br, qd, p.viscous_friction,
                                                    p.coulomb_friction)]
        m, lc, inertia = self._m, self._lc, self._i
        if self._n == 1:
            d11 = m[0] * lc[0] ** 2 + inertia[0] + self._jr[0]
            torque[0] -= m[0] * g * lc[0] * math.cos(q[0])
            return [torque[0] / d11]
        l1 = p.link_length[0]
        c2, s2 = math.cos(q[1]), math.sin(q[1])
        d11 = (m[0] * lc[0] ** 2 + m[1] * (l1**2 + lc[1] ** 2 + 2.0 * l1 * lc[1] * c2)
               + inertia[0] + inertia[1] + self._jr[0])
        d12 = m[1] * (lc[1] ** 2 + l1 * lc[1] * c2) + inertia[1]
        d22 = m[1] * lc[1] ** 2 + inertia[1] + self._jr[1]
        hc = -m[1] * l1 * lc[1] * s2
        # C(q, q') q' of the elbow arm, and gravity G(q) in the vertical plane.
        cq1 = hc * qd[1] * (2.0 * qd[0] + qd[1])
        cq2 = -hc * qd[0] ** 2
        c12 = math.cos(q[0] + q[1])
        g1 = (m[0] * lc[0] + m[1] * l1) * g * math.cos(q[0]) + m[1] * lc[1] * g * c12
        g2 = m[1] * lc[1] * g * c12
        r1, r2 = torque[0] - cq1 - g1, torque[1] - cq2 - g2
        det = d11 * d22 - d12 * d12
        return [(d22 * r1 - d12 * r2) / det, (d11 * r2 - d12 * r1) / det]

    def _derivative(self, state: list[float], voltages: Sequence[float],
                    torque: Sequence[bool] | None = None) -> list[float]:
        n = self._n
        q, qd = state[:n], state[n:2 * n]
        if self._electrical:
            p = self.params
            i = state[2 * n:]
            di = [(v - res * ii - kb * w / r) / L for v, res, ii, kb, w, r, L in
                  zip(voltages, p.resistance, i, p.back_emf_constant, qd, self._r,
                      p.inductance)]
            if torque is not None:  # the current loop holds these joints' currents
                di = [0.0 if t else d for t, d in zip(torque, di)]
            return qd + self.accelerations(q, qd, i) + di
        currents = self.currents_static(voltages, qd)
        if torque is not None:
            currents = [u * a if t else i for u, a, t, i in
                        zip(voltages, self._amps_per_torque, torque, currents)]
        return qd + self.accelerations(q, qd, currents)

    def step(self, voltages: Sequence[float], h: float) -> None:
        """One RK4 step of ``h`` with the voltages held."""
        if self._fast is not None:
            self._fast(voltages, h)
            return
        self._rk4(voltages, None, h)

    def _rk4(self, inputs: Sequence[float], torque: Sequence[bool] | None, h: float) -> None:
        """One RK4 step of :meth:`_derivative`, any model (L > 0, Coulomb friction), with the
        inputs held: volts, or where ``torque[j]``, joint ``j``'s motor torque."""
        if torque is not None:
            held = [u * a for u, a in zip(inputs, self._amps_per_torque)]
            if self._electrical:  # the current loop sets these joints' currents
                self.currents = [i if t else c for i, t, c in zip(held, torque, self.currents)]
        state = self.positions + self.velocities
        if self._electrical:
            state += self.currents
        f = self._derivative
        k1 = f(state, inputs, torque)
        k2 = f([s + 0.5 * h * k for s, k in zip(state, k1)], inputs, torque)
        k3 = f([s + 0.5 * h * k for s, k in zip(state, k2)], inputs, torque)
        k4 = f([s + h * k for s, k in zip(state, k3)], inputs, torque)
        new = [s + h / 6.0 * (a + 2.0 * b + 2.0 * c + d)
               for s, a, b, c, d in zip(state, k1, k2, k3, k4)]
        n = self._n
        self.positions, self.velocities = new[:n], new[n:2 * n]
        if self._electrical:
            self.currents = new[2 * n:]
        else:
            self.currents = self.currents_static(inputs, self.velocities)
            if torque is not None:
                self.currents = [i if t else c for i, t, c in zip(held, torque, self.currents)]


    # The closed-form L = 0 steps: the same RK4 and dynamics as :meth:`accelerations`, unrolled
    # on plain floats (about 4x faster, which is what lockstep sweeps of the arm pay for).

    def _acceleration_one_link(self, q: float, w: float, v: float) -> float:
        friction = self.params.coulomb_friction[0]
        torque = self._drive[0] * v - self._damping[0] * w - self._g1 * math.cos(q)
        if friction:
            torque -= friction * math.tanh(w / self.params.coulomb_velocity)
        return torque * self._inv_d11

    def _step_one_link(self, voltages: Sequence[float], h: float) -> None:
        v = voltages[0]
        q, w = self.positions[0], self.velocities[0]
        f, half = self._acceleration_one_link, 0.5 * h
        a1 = f(q, w, v)
        w2 = w + half * a1
        a2 = f(q + half * w, w2, v)
        w3 = w + half * a2
        a3 = f(q + half * w2, w3, v)
        w4 = w + h * a3
        a4 = f(q + h * w3, w4, v)
        w_new = w + h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        self.positions = [q + h / 6.0 * (w + 2.0 * w2 + 2.0 * w3 + w4)]
        self.velocities = [w_new]
        self.currents = [(v - self._kb_r[0] * w_new) / self.params.resistance[0]]

    def _acceleration_two_link(self, q1: float, q2: float, w1: float, w2: float, v1: float,
                               v2: float) -> tuple[float, float]:
        p = self.params
        t1 = self._drive[0] * v1 - self._damping[0] * w1
        t2 = self._drive[1] * v2 - self._damping[1] * w2
        f1, f2 = p.coulomb_friction
        if f1:
            t1 -= f1 * math.tanh(w1 / p.coulomb_velocity)
        if f2:
            t2 -= f2 * math.tanh(w2 / p.coulomb_velocity)
        c2, s2 = math.cos(q2), math.sin(q2)
        d11 = self._d11_0 + self._d11_c * c2
        d12 = self._d12_0 + self._d12_c * c2
        d22 = self._d22
        hc = -self._hc * s2
        c12 = math.cos(q1 + q2)
        g2 = self._g12 * c12
        r1 = t1 - hc * w2 * (2.0 * w1 + w2) - self._g1a * math.cos(q1) - g2
        r2 = t2 + hc * w1 * w1 - g2
        det = d11 * d22 - d12 * d12
        return (d22 * r1 - d12 * r2) / det, (d11 * r2 - d12 * r1) / det

    def _step_two_link(self, voltages: Sequence[float], h: float) -> None:
        v1, v2 = voltages[0], voltages[1]
        q1, q2 = self.positions
        w1, w2 = self.velocities
        f, half = self._acceleration_two_link, 0.5 * h
        a1, b1 = f(q1, q2, w1, w2, v1, v2)
        w1b, w2b = w1 + half * a1, w2 + half * b1
        a2, b2 = f(q1 + half * w1, q2 + half * w2, w1b, w2b, v1, v2)
        w1c, w2c = w1 + half * a2, w2 + half * b2
        a3, b3 = f(q1 + half * w1b, q2 + half * w2b, w1c, w2c, v1, v2)
        w1d, w2d = w1 + h * a3, w2 + h * b3
        a4, b4 = f(q1 + h * w1c, q2 + h * w2c, w1d, w2d, v1, v2)
        sixth = h / 6.0
        n1 = w1 + sixth * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        n2 = w2 + sixth * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
        self.positions = [q1 + sixth * (w1 + 2.0 * w1b + 2.0 * w1c + w1d),
                          q2 + sixth * (w2 + 2.0 * w2b + 2.0 * w2c + w2d)]
        self.velocities = [n1, n2]
        res = self.params.resistance
        self.currents = [(v1 - self._kb_r[0] * n1) / res[0], (v2 - self._kb_r[1] * n2) / res[1]]


    def advance(self, voltages: Sequence[float], h: float, steps: int) -> list[list[float]]:
        """A control period of closed-form steps on local floats (L = 0, no Coulomb friction:
        the shipped arms), the same operations as :meth:`_step_one_link` and
        :meth:`_step_two_link` in the same order; else step by step (:meth:`Plant.advance`)."""
        if self._fast is None or any(self.params.coulomb_friction):
            return super().advance(voltages, h, steps)
        res, kb_r = self.params.resistance, self._kb_r
        if self._n == 1:
            v = voltages[0]
            path = self._advance_one_link(self._drive[0] * v, self._damping[0], h, steps)
            self.currents = [(v - kb_r[0] * self.velocities[0]) / res[0]]
            return [path]
        v1, v2 = voltages[0], voltages[1]
        paths = self._advance_two_link(self._drive[0] * v1, self._drive[1] * v2,
                                       self._damping[0], self._damping[1], h, steps)
        w1, w2 = self.velocities
        self.currents = [(v1 - kb_r[0] * w1) / res[0], (v2 - kb_r[1] * w2) / res[1]]
        return paths

    def advance_torques(self, inputs: Sequence[float], torque: Sequence[bool], h: float,
                        steps: int) -> list[list[float]]:
        """As :meth:`advance`, where joint ``j`` takes ``inputs[j]`` as its motor's torque on
        the joint side (N m) if ``torque[j]``: the current ``r tau / Km`` whatever the winding's
        voltage (an ideal current loop), so no back EMF brakes it; else volts. The same closed
        form steps as :meth:`advance` (L = 0 or every joint in torque, no Coulomb friction),
        else RK4 of the full model step by step."""
        torques = [u if t else self._drive[j] * u for j, (u, t) in enumerate(zip(inputs, torque))]
        damping = [m if t else d for m, d, t in zip(self._mechanical, self._damping, torque)]
        closed_form = (not self._electrical or all(torque)) \
            and not any(self.params.coulomb_friction)
        if not closed_form:
            paths: list[list[float]] = [[] for _ in range(self.dof)]
            for _ in range(steps):
                self._rk4(inputs, torque, h)
                for path, q in zip(paths, self.positions):
                    path.append(q)
            return paths
        if self._n == 1:
            paths = [self._advance_one_link(torques[0], damping[0], h, steps)]
        else:
            paths = self._advance_two_link(torques[0], torques[1], damping[0], damping[1], h,
                                           steps)
        res, kb_r = self.params.resistance, self._kb_r
        self.currents = [u * a if t else (u - kb * w) / r for u, a, t, kb, w, r in
                         zip(inputs, self._amps_per_torque, torque, kb_r, self.velocities, res)]
        return paths

    def torque_constants(self) -> list[float]:
        return [1.0 / a for a in self._amps_per_torque]

    def rest_inertias(self) -> list[float]:
        """Each joint's diagonal of ``D(q) + Jm / r^2`` at the initial position."""
        if self._n == 1:
            return [1.0 / self._inv_d11]
        c2 = math.cos(self.params.initial_position[1])
        return [self._d11_0 + self._d11_c * c2, self._d22]

    def mechanical_damping(self) -> list[float]:
        return list(self._mechanical)

    def _advance_one_link(self, drive: float, damping: float, h: float,
                          steps: int) -> list[float]:
        """``steps`` RK4 steps of the 1-link arm whose motor torque is ``drive - damping q'``
        (a voltage's, or a torque's: :meth:`_precompute`); positions and velocities set, the
        caller sets the current."""
        g1, inv_d11 = self._g1, self._inv_d11
        cos, half, sixth = math.cos, 0.5 * h, h / 6.0
        q, w = self.positions[0], self.velocities[0]
        path = []
        for _ in range(steps):
            a1 = (drive - damping * w - g1 * cos(q)) * inv_d11
            w2 = w + half * a1
            a2 = (drive - damping * w2 - g1 * cos(q + half * w)) * inv_d11
            w3 = w + half * a2
            a3 = (drive - damping * w3 - g1 * cos(q + half * w2)) * inv_d11
            w4 = w + h * a3
            a4 = (drive - damping * w4 - g1 * cos(q + h * w3)) * inv_d11
            q, w = (q + sixth * (w + 2.0 * w2 + 2.0 * w3 + w4),
                    w + sixth * (a1 + 2.0 * a2 + 2.0 * a3 + a4))
            path.append(q)
        self.positions, self.velocities = [q], [w]
        return path

    def _advance_two_link(self, drive1: float, drive2: float, damping1: float, damping2: float,
                          h: float, steps: int) -> list[list[float]]:
        """RK4 as :meth:`_step_two_link`, each of its four evaluations of
        :meth:`_acceleration_two_link` (without the friction these arms have none of) written
        out in the loop: a function call per evaluation cost a fifth of the time. Joint j's
        motor torque is ``drive_j - damping_j q'_j``; the caller sets the currents."""
        d11_0, d11_c, d12_0, d12_c, d22 = (self._d11_0, self._d11_c, self._d12_0, self._d12_c,
                                           self._d22)
        minus_hc0, g1a, g12 = -self._hc, self._g1a, self._g12  # -hc0 sin(q2): (-hc0) sin(q2)
        cos, sin, half, sixth = math.cos, math.sin, 0.5 * h, h / 6.0
        (q1, q2), (w1, w2) = self.positions, self.velocities
        path1, path2 = [], []
        for _ in range(steps):
            # k1 at (q, w): D(q2) [a, b] = torque - C(q, w) w - G(q), solved by Cramer's rule
            c2 = cos(q2)
            d11, d12, hc = d11_0 + d11_c * c2, d12_0 + d12_c * c2, minus_hc0 * sin(q2)
            g2 = g12 * cos(q1 + q2)
            r1 = drive1 - damping1 * w1 - hc * w2 * (2.0 * w1 + w2) - g1a * cos(q1) - g2
            r2 = drive2 - damping2 * w2 + hc * w1 * w1 - g2
            det = d11 * d22 - d12 * d12
            a1, b1 = (d22 * r1 - d12 * r2) / det, (d11 * r2 - d12 * r1) / det
            w1b, w2b = w1 + half * a1, w2 + half * b1
            # k2 at (q + h/2 w, w + h/2 k1)
            p1, p2 = q1 + half * w1, q2 + half * w2
            c2 = cos(p2)
            d11, d12, hc = d11_0 + d11_c * c2, d12_0 + d12_c * c2, minus_hc0 * sin(p2)
            g2 = g12 * cos(p1 + p2)
            r1 = drive1 - damping1 * w1b - hc * w2b * (2.0 * w1b + w2b) - g1a * cos(p1) - g2
            r2 = drive2 - damping2 * w2b + hc * w1b * w1b - g2
            det = d11 * d22 - d12 * d12
            a2, b2 = (d22 * r1 - d12 * r2) / det, (d11 * r2 - d12 * r1) / det
            w1c, w2c = w1 + half * a2, w2 + half * b2
            # k3 at (q + h/2 w_b, w + h/2 k2)
            p1, p2 = q1 + half * w1b, q2 + half * w2b
            c2 = cos(p2)
            d11, d12, hc = d11_0 + d11_c * c2, d12_0 + d12_c * c2, minus_hc0 * sin(p2)
            g2 = g12 * cos(p1 + p2)
            r1 = drive1 - damping1 * w1c - hc * w2c * (2.0 * w1c + w2c) - g1a * cos(p1) - g2
            r2 = drive2 - damping2 * w2c + hc * w1c * w1c - g2
            det = d11 * d22 - d12 * d12
            a3, b3 = (d22 * r1 - d12 * r2) / det, (d11 * r2 - d12 * r1) / det
            w1d, w2d = w1 + h * a3, w2 + h * b3
            # k4 at (q + h w_c, w + h k3)
            p1, p2 = q1 + h * w1c, q2 + h * w2c
            c2 = cos(p2)
            d11, d12, hc = d11_0 + d11_c * c2, d12_0 + d12_c * c2, minus_hc0 * sin(p2)
            g2 = g12 * cos(p1 + p2)
            r1 = drive1 - damping1 * w1d - hc * w2d * (2.0 * w1d + w2d) - g1a * cos(p1) - g2
            r2 = drive2 - damping2 * w2d + hc * w1d * w1d - g2
            det = d11 * d22 - d12 * d12
            a4, b4 = (d22 * r1 - d12 * r2) / det, (d11 * r2 - d12 * r1) / det
            q1, q2 = (q1 + sixth * (w1 + 2.0 * w1b + 2.0 * w1c + w1d),
                      q2 + sixth * (w2 + 2.0 * w2b + 2.0 * w2c + w2d))
            w1, w2 = (w1 + sixth * (a1 + 2.0 * a2 + 2.0 * a3 + a4),
                      w2 + sixth * (b1 + 2.0 * b2 + 2.0 * b3 + b4))
            path1.append(q1)
            path2.append(q2)
        self.positions, self.velocities = [q1, q2], [w1, w2]
        return [path1, path2]


def linearise_one_link(params: ArmParams) -> tuple[float, float]:
    """``(gain, pole)`` of the 1-link arm's voltage -> angle model ``gain / (s (s + pole))``
    at q' = 0 with L = 0 (gravity, a load, left out), from the voltage form (8)."""
    if params.links != 1:
        raise ValueError("linearise_one_link needs links = 1")
    r = 1.0 / params.gear_reduction[0]
    res, km, kb = params.resistance[0], params.torque_constant[0], params.back_emf_constant[0]
    mass, com, inertia = with_payload(params.link_mass[0], params.link_com[0],
                                       params.link_inertia[0], params.link_length[0],
                                       params.payload_mass)
    d = mass * com**2 + inertia
    m_volts = res * params.rotor_inertia[0] / (km * r) + res * r * d / km
    n_volts = (res * params.rotor_damping[0] / (km * r) + kb / r
               + res * r * params.viscous_friction[0] / km)
    return 1.0 / m_volts, n_volts / m_volts


# ---------------------------------------------------------------------------- driven in torque


@dataclass(frozen=True)
class Motor:
    """One joint's motor as a torque-commanded drive sees it (a CiA 402 servo drive, an ODrive):
    its current loop, taken as ideal, makes the motor torque it is asked for by putting on the
    armature the voltage that drives that current at the present speed (L = 0, eq. (7)):
    ``V = R tau / Km + Kb theta'`` with ``theta' = gear q'``. Every plant takes volts, so a
    drive turns its torque into volts with :meth:`voltage` each physics step, held over the step
    (a current loop of about the physics rate) and bounded by its supply.

    ``inertia`` is what the drive's tuning sees at the motor shaft: the rotor and the joint's
    load reflected through the gear (at the plant's initial position)."""

    resistance: float  # ohm
    torque_constant: float  # N m/A
    back_emf_constant: float  # V s/rad
    gear_reduction: float  # motor turns per joint turn
    inertia: float  # kg m^2 at the motor shaft

    def voltage(self, torque: float, velocity: float) -> float:
        """The armature voltage that makes ``torque`` (N m at the motor shaft) at the joint
        velocity ``velocity`` (rad/s)."""
        return (self.resistance * torque / self.torque_constant
                + self.back_emf_constant * self.gear_reduction * velocity)

    def torque(self, voltage: float, velocity: float) -> float:
        """The motor torque (N m) that ``voltage`` makes at the joint velocity ``velocity``."""
        return self.torque_constant * (voltage - self.back_emf_constant * self.gear_reduction
                                       * velocity) / self.resistance


def motors(plant: Plant) -> list[Motor]:
    """The motor behind each joint of ``plant``: an arm's own (its motor and link data); for a
    transfer function, the default arm's, whose linearisation T(s) of (62) is (the module's
    derivation)."""
    if isinstance(plant, ArmPlant):
        p = plant.params
        if plant.dof == 1:
            load = [1.0 / plant._inv_d11]
        else:
            q2 = p.initial_position[1]
            load = [plant._d11_0 + plant._d11_c * math.cos(q2), plant._d22]
        # Joint side (D_jj + Jm / r^2) to the motor side: times r^2.
        return [Motor(res, km, kb, g, d / g**2) for res, km, kb, g, d in
                zip(p.resistance, p.torque_constant, p.back_emf_constant, p.gear_reduction,
                    load)]
    arm = motors(ArmPlant(ArmParams(), 1e-3))[0]
    return [arm] * plant.dof


# ---------------------------------------------------------------------------- the [plant] table


def make_plant(kind: str, params: Any, h: float) -> Plant:
    """Build the plant ``kind`` (as the config names it: :data:`rtloop.settings.registry.PLANTS`)
    with its validated parameters and physics step ``h``."""
    return PLANTS.load(kind)(params, h)


def plant_interfaces(kind: str, params: Any) -> tuple[str, ...]:
    """The command interfaces an emulated drive can drive the plant ``kind`` with: its
    params' where they say it (a state-space model's input), else its class's."""
    own = getattr(params, "command_interfaces", None)
    if isinstance(own, tuple):
        return own
    return tuple(PLANTS.load(kind).command_interfaces)


MIN_PHYSICS_STEP = 1e-6  # s
MAX_PHYSICS_SUBSTEPS = 1000  # physics steps per control tick


@dataclass(frozen=True, kw_only=True)
class PlantSettings:
    """``[plant]``: the kind, its validated table (``[plant.<kind>]``), and the physics steps
    per control period (``physics_step`` must divide ``run.period``)."""

    kind: str = setting(dataclasses.MISSING, "the plant model: a transfer function, the "
                                             "arm of (1)-(8), or a state-space model per "
                                             "joint", kinds=PLANTS)
    physics_step: float = setting(0.0005, "s, a fixed physics step; it divides run.period, "
                                          f"at most {MAX_PHYSICS_SUBSTEPS} per period",
                                  ge=MIN_PHYSICS_STEP)
    velocity_loop_hz: float = setting(20.0, "Hz: an emulated drive's velocity loop (a joint "
                                            "commanded in velocity or position), a PI with "
                                            "its double pole there; at most 0.05 / physics_step",
                                      gt=0.0)
    position_loop_hz: float = setting(4.0, "Hz: an emulated drive's position loop (a joint "
                                           "commanded in position) around it, a P; at most "
                                           "velocity_loop_hz / 4", gt=0.0)
    params: Any  # what the kind's parse returned: IdentifiedParams, ArmParams, a plugin's
    substeps: int

    @property
    def dof(self) -> int:
        return getattr(self.params, "dof", 1)


def parse_plant_settings(s: Section, period: float) -> PlantSettings:
    """Validate ``[plant]`` for a run of control period ``period`` (s); finishes ``s``. The
    physics step is bounded below, and in steps per tick, so that no config makes one tick take
    forever."""
    kind, params = s.choose(PLANTS, PlantSettings)
    physics_step = read_setting(PlantSettings, s, "physics_step", le=period)
    substeps = round(period / physics_step)
    if substeps > MAX_PHYSICS_SUBSTEPS:
        raise s.error("physics_step", f"gives {substeps} physics steps per tick, at most "
                                      f"{MAX_PHYSICS_SUBSTEPS} (run.period / {physics_step:g} s)")
    if abs(substeps * physics_step - period) > 1e-9 * period:
        raise s.error("physics_step", f"must divide run.period = {period:g} s "
                                      f"(got {physics_step:g} s)")
    velocity_hz = read_setting(PlantSettings, s, "velocity_loop_hz", le=0.05 / physics_step)
    position_hz = read_setting(PlantSettings, s, "position_loop_hz", le=velocity_hz / 4)
    s.finish()
    cls = PLANTS.load(kind)
    if not PLANTS.is_builtin(cls):  # a plugin: its joint count, and that it builds
        dof = getattr(params, "dof", 1)
        if isinstance(dof, bool) or not isinstance(dof, int) or not 1 <= dof <= MAX_JOINTS:
            raise s.error(cls.kind, f"the {kind} plant's params give dof = {dof!r}: an "
                                    f"integer from 1 to {MAX_JOINTS}")
        with PLANTS.guard(cls, s, "kind", "its constructor"):
            cls(params, physics_step)
    return PlantSettings(kind=kind, physics_step=physics_step, velocity_loop_hz=velocity_hz,
                         position_loop_hz=position_hz, params=params, substeps=substeps)
