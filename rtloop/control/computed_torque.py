"""Computed torque across the joints of an arm, kind ``computed_torque`` (``[controller]``).

The inverse dynamics of the arm of (1)-(8), from the law's own model of it
(``[controller.computed_torque.model]``, the keys of ``[plant.arm]``: what the engineer believes
of the arm, never read from the plant), linearise and decouple the joints; a PD (plus an
optional integral) on each joint's error places its poles:

    v   = yd'' + kd (yd' - q') + kp (yd - q) + ki int(yd - q)
    tau = (D(q) + Jm / r^2) v + C(q, q') q' + G(q) + (Bm / r^2 + b) q' + fc tanh(q' / vc)

tau is each joint's motor torque on the joint side (``Km i / r``), the one the arm's (1)-(2) ask
for the acceleration v. ``yd``, ``yd'``, ``yd''`` come from the reference model (15) of every
joint (``K``, as the RAC's), started at the measured state (Remark 3.2), so the two laws track
the same desired trajectory. The command (``output``):

- ``"voltage"`` (the default): the motor's electrical model (3) in its singular limit (7), L = 0,
  in between: ``V = R r tau / Km + Kb q' / r``. The paper's rig, and configs/two_link.toml's, is
  voltage-commanded (a D/A and a voltage amplifier), so this is the law for it;
- ``"torque"``: tau itself, N m, for an actuator whose drive closes the current loop (the
  motor's electrical model is then the drive's business);
- ``"current"``: ``i = r tau / Km``, A, for a drive commanded in current.

The integrator is held on a tick whose command the loop's clamp cut while the error pushes
further into the saturation (conditional integration).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import MISSING, dataclass
from typing import Any

from emulator.plant import ArmParams, parse_arm, with_payload
from rtloop.control.base import JointsController, ParameterLayout, choice
from rtloop.control.reference_model import (
    InnerLoopGains,
    ReferenceModel,
    reference_model_coefficients,
)
from rtloop.errors import ConfigError
from rtloop.settings.declare import MAX_GAIN, Section, read_setting, setting

OUTPUTS = ("voltage", "current", "torque")


@dataclass(frozen=True, kw_only=True)
class ComputedTorqueSettings:
    """``[controller.computed_torque]``: the gains; the arm's model is its sub-table
    ``[controller.computed_torque.model]`` (the keys of ``[plant.arm]``, ``links`` first: one
    element per link in each per-joint array below)."""

    output: str = setting("voltage", "the command interface it outputs: volts through the "
                                     "motor model, or the drive's current or torque",
                          choices=OUTPUTS)
    K: tuple[float, ...] = setting(MISSING, "[k1, k2] of every joint's reference model (15), "
                                            "1/s^2, 1/s (as the RAC's K)",
                                   gt=0.0, le=MAX_GAIN, length=2)
    kp: tuple[float, ...] = setting(MISSING, "1/s^2 per joint: the error's stiffness",
                                    gt=0.0, le=MAX_GAIN)
    kd: tuple[float, ...] = setting(MISSING, "1/s per joint: the error's damping",
                                    ge=0.0, le=MAX_GAIN)
    ki: tuple[float, ...] = setting((0.0,), "1/s^3 per joint: the error's integral; 0: none",
                                    ge=0.0, le=MAX_GAIN)


@dataclass(frozen=True)
class ComputedTorqueParams:
    """The validated table: the gains per joint and the law's model of the arm."""

    output: str
    k1: float
    k2: float
    kp: tuple[float, ...]
    kd: tuple[float, ...]
    ki: tuple[float, ...]
    model: ArmParams


def parse(s: Section, period: float) -> ComputedTorqueParams:
    t = s.section("computed_torque", required=True)
    model_section = t.section("model", required=True)
    model = parse_arm(model_section)
    n = model.links
    k1, k2 = read_setting(ComputedTorqueSettings, t, "K")
    gains = {name: read_setting(ComputedTorqueSettings, t, name, length=n,
                                **({"default": (0.0,) * n} if name == "ki" else {}))
             for name in ("kp", "kd", "ki")}
    params = ComputedTorqueParams(read_setting(ComputedTorqueSettings, t, "output"), k1, k2,
                                  gains["kp"], gains["kd"], gains["ki"], model)
    if not ArmModel(model).finite():  # extreme but valid values can still overflow
        raise ConfigError(model_section.file, model_section.path, "the arm model's inertias "
                          "and gains are not finite (a value too large?)")
    t.finish()
    return params


# The model's keys in the numeric form, in ArmParams' order: one float, or one per link.
_MODEL_FIELDS = tuple(f.name for f in dataclasses.fields(ArmParams))
_PER_LINK = frozenset(f.name for f in dataclasses.fields(ArmParams)
                      if isinstance(f.default, tuple))


def _model_size(name: str, links: int) -> int:
    return links if name in _PER_LINK else 1


class ArmModel:
    """The law's model of the arm: its inverse dynamics, plain floats (built at a tick boundary
    from the numeric form, so a change of the model is numbers only)."""

    def __init__(self, p: ArmParams) -> None:
        n = self.links = p.links
        masses, coms, inertias = list(p.link_mass), list(p.link_com), list(p.link_inertia)
        masses[-1], coms[-1], inertias[-1] = with_payload(
            masses[-1], coms[-1], inertias[-1], p.link_length[-1], p.payload_mass)
        r = [1.0 / g for g in p.gear_reduction]
        rotor = [jm / ri**2 for jm, ri in zip(p.rotor_inertia, r)]  # Jm / r^2, joint side
        self.damping = [bm / ri**2 + b for bm, ri, b in
                        zip(p.rotor_damping, r, p.viscous_friction)]
        self.coulomb = list(p.coulomb_friction)
        self.coulomb_velocity = p.coulomb_velocity
        self.volts_per_torque = [res * ri / km for res, ri, km in
                                 zip(p.resistance, r, p.torque_constant)]
        self.back_emf = [kb / ri for kb, ri in zip(p.back_emf_constant, r)]
        self.amps_per_torque = [ri / km for ri, km in zip(r, p.torque_constant)]
        m, lc, inertia, g = masses, coms, inertias, p.gravity
        if n == 1:
            self.d11_0, self.g1a = m[0] * lc[0] ** 2 + inertia[0] + rotor[0], m[0] * g * lc[0]
            self.d11_c = self.d12_0 = self.d12_c = self.d22 = self.hc = self.g12 = 0.0
            return
        l1 = p.link_length[0]
        self.d11_0 = (m[0] * lc[0] ** 2 + m[1] * (l1**2 + lc[1] ** 2) + inertia[0] + inertia[1]
                      + rotor[0])
        self.d11_c = 2.0 * m[1] * l1 * lc[1]
        self.d12_0, self.d12_c = m[1] * lc[1] ** 2 + inertia[1], m[1] * l1 * lc[1]
        self.d22 = m[1] * lc[1] ** 2 + inertia[1] + rotor[1]
        self.hc = m[1] * l1 * lc[1]
        self.g1a, self.g12 = (m[0] * lc[0] + m[1] * l1) * g, m[1] * lc[1] * g

    def finite(self) -> bool:
        """Whether every number of the model is finite."""
        numbers = [*self.damping, *self.coulomb, *self.volts_per_torque, *self.back_emf,
                   *self.amps_per_torque, self.d11_0, self.d11_c, self.d12_0, self.d12_c,
                   self.d22, self.hc, self.g1a, self.g12]
        return all(math.isfinite(x) for x in numbers)

    def torques(self, q: Sequence[float], qd: Sequence[float],
                v: Sequence[float]) -> list[float]:
        """``(D(q) + Jm/r^2) v + C(q, q') q' + G(q) + friction``: each joint's motor torque."""
        tau = [(self.damping[j] * qd[j]
                + (self.coulomb[j] * math.tanh(qd[j] / self.coulomb_velocity)
                   if self.coulomb[j] else 0.0)) for j in range(self.links)]
        if self.links == 1:
            tau[0] += self.d11_0 * v[0] + self.g1a * math.cos(q[0])
            return tau
        c2, s2 = math.cos(q[1]), math.sin(q[1])
        d11, d12 = self.d11_0 + self.d11_c * c2, self.d12_0 + self.d12_c * c2
        hc = -self.hc * s2
        g2 = self.g12 * math.cos(q[0] + q[1])
        tau[0] += d11 * v[0] + d12 * v[1] + hc * qd[1] * (2.0 * qd[0] + qd[1]) \
            + self.g1a * math.cos(q[0]) + g2
        tau[1] += d12 * v[0] + self.d22 * v[1] - hc * qd[0] * qd[0] + g2
        return tau


class ComputedTorqueController(JointsController):
    """See the module docstring; ``desired`` is each joint's reference-model output yd."""

    kind = "computed_torque"
    keys = ComputedTorqueSettings
    parse = staticmethod(parse)
    signal_names = ("desired_velocity", "xi", "xi_dot", "acceleration", "torque", "integral")

    def __init__(self, params: ComputedTorqueParams, period: float, joints: int) -> None:
        if params.model.links != joints:
            raise ValueError(f"computed_torque: the model has {params.model.links} link(s), "
                             f"the rig {joints} joint(s)")
        gains = InnerLoopGains(params.k1, params.k2, params.k1)
        self.models = [ReferenceModel(gains, period) for _ in range(joints)]
        super().__init__(params, period, joints)

    @classmethod
    def output_interface(cls, params: ComputedTorqueParams) -> str:
        return params.output

    @classmethod
    def joints_problem(cls, params: ComputedTorqueParams, joints: int) -> tuple[str, str] | None:
        links = params.model.links
        if links != joints:
            return ("computed_torque.model.links", f"the model has {links} link(s), the rig "
                                                   f"{joints} joint(s)")
        return None

    @classmethod
    def layout(cls, params: ComputedTorqueParams) -> ParameterLayout:
        n = params.model.links
        return ParameterLayout(("K", 2), ("reference_model", 6), ("kp", n), ("kd", n),
                               ("ki", n), ("output", 1),
                               *((f"model.{name}", _model_size(name, n))
                                 for name in _MODEL_FIELDS))

    @classmethod
    def encode(cls, params: ComputedTorqueParams, period: float) -> list[float]:
        gains = InnerLoopGains(params.k1, params.k2, params.k1)
        model: list[float] = []
        for name in _MODEL_FIELDS:
            value = getattr(params.model, name)
            model += [float(v) for v in value] if isinstance(value, tuple) else [float(value)]
        return [params.k1, params.k2, *reference_model_coefficients(gains, period),
                *params.kp, *params.kd, *params.ki, float(OUTPUTS.index(params.output)), *model]

    @classmethod
    def decode(cls, fields: dict[str, list[float]]) -> ComputedTorqueParams:
        model: dict[str, Any] = {}
        for name in _MODEL_FIELDS:
            values = fields[f"model.{name}"]
            model[name] = tuple(values) if name in _PER_LINK else values[0]
        model["links"] = int(model["links"])
        k1, k2 = fields["K"]
        return ComputedTorqueParams(OUTPUTS[int(fields["output"][0])], k1, k2,
                                    tuple(fields["kp"]), tuple(fields["kd"]), tuple(fields["ki"]),
                                    ArmParams(**model))

    def _load(self, fields: dict[str, list[float]]) -> None:
        if choice(OUTPUTS, fields["output"][0], "output") != self.command_interface:
            raise ValueError(f"{self.kind}: the command interface cannot change while running "
                             f"(it outputs {self.command_interface})")
        params = self.decode(fields)
        if params.model.links != self.joints:
            raise ValueError(f"{self.kind}: the model's links cannot change while running")
        try:
            model = ArmModel(params.model)
        except (ValueError, ZeroDivisionError, OverflowError) as exc:
            raise ValueError(f"{self.kind}: the model does not hold ({exc})") from None
        gains = InnerLoopGains(params.k1, params.k2, params.k1)
        coefficients = fields["reference_model"]
        for reference_model in self.models:
            reference_model.load(gains, coefficients)
        self.kp, self.kd, self.ki = list(params.kp), list(params.kd), list(params.ki)
        self.model = model
        self.to_command = (model.volts_per_torque if self.command_interface == "voltage" else
                           model.amps_per_torque if self.command_interface == "current" else
                           None)

    def reset(self) -> None:
        n = self.joints
        for model in self.models:
            model.reset()
        self.desired = [0.0] * n
        self.desired_velocity = [0.0] * n
        self.xi, self.xi_dot = [0.0] * n, [0.0] * n
        self.acceleration, self.torque = [0.0] * n, [0.0] * n
        self.integral = [0.0] * n
        self.commands = [0.0] * n

    def update(self, t: float, references: Sequence[float], positions: Sequence[float],
               velocities: Sequence[float]) -> list[float]:
        dt = self.period
        n = self.joints
        for j, model in enumerate(self.models):
            if not model.started:
                model.start(positions[j], velocities[j])
            self.desired[j], self.desired_velocity[j] = model.position, model.velocity
            e = model.position - positions[j]
            e_dot = model.velocity - velocities[j]
            self.xi[j], self.xi_dot[j] = -e, -e_dot
            self.acceleration[j] = (model.acceleration(references[j]) + self.kd[j] * e_dot
                                    + self.kp[j] * e + self.ki[j] * self.integral[j])
            self.integral[j] += dt * e
            model.advance(references[j])
        tau = self.torque = self.model.torques(positions, velocities, self.acceleration)
        to_command = self.to_command
        if to_command is None:
            self.commands = list(tau)
        elif self.command_interface == "voltage":
            back_emf = self.model.back_emf
            self.commands = [to_command[j] * tau[j] + back_emf[j] * velocities[j]
                             for j in range(n)]
        else:
            self.commands = [to_command[j] * tau[j] for j in range(n)]
        return self.commands

    def clamp_feedback(self, excesses: Sequence[float]) -> None:
        """Hold the integral of a joint whose command was cut while its error pushes further."""
        dt = self.period
        for j, excess in enumerate(excesses):
            if excess and excess * -self.xi[j] > 0.0:
                self.integral[j] -= dt * -self.xi[j]

    def joint_signals(self, joint: int) -> tuple[float, ...]:
        return (self.desired_velocity[joint], self.xi[joint], self.xi_dot[joint],
                self.acceleration[joint], self.torque[joint], self.integral[joint])

