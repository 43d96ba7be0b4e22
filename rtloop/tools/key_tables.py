"""Every table of a config whose keys are declared once (:func:`rtloop.settings.declare.setting`),
by its TOML name: what ``rtloop settings [TABLE]`` prints, and what the docs' key reference is
generated from at build time (docs/gen_parts.py; tests/test_settings.py checks that no
declaration is missing here).

``NAME`` stands for a joint's name; a signal's keys (``[joints.NAME.reference]``,
``[joints.NAME.disturbance]``) are listed per kind as ``signal.<kind>``.
"""

from __future__ import annotations

from drivers.can import CanParams
from drivers.comedi import ComediParams
from drivers.daq import DaqParams
from drivers.inprocess import InProcessOutput, InProcessSensors
from emulator.can_drive import DriveParams, DriveSetup
from emulator.config import EmulatorSettings
from emulator.daq_card import CardSettings
from emulator.plant import (
    ArmParams,
    IdentifiedParams,
    PlantSettings,
    StateSpaceJoint,
    StateSpaceParams,
)
from rtloop.config.schema import (
    ActuatorSettings,
    ControlSettings,
    JointLimits,
    JointSettings,
    TelemetrySettings,
)
from rtloop.control import (
    ControllerSettings,
    RigControllerSettings,
    computed_torque,
    pd,
    pid,
    rac,
    signals,
)
from rtloop.identify.config import IdentifySettings
from rtloop.settings.declare import key_reference
from rtloop.settings.driver_settings import DriverSettings
from rtloop.settings.rig import JointWiring, RigSettings, TruthSettings
from rtloop.settings.run_settings import (
    CompanionSettings,
    OverrunSettings,
    RealtimeSettings,
    RunSettings,
)
from rtloop.system.security import CurveClient, CurveServer
from rtloop.wire import vesc

TABLES: dict[str, type] = {
    "run": RunSettings, "run.realtime": RealtimeSettings, "run.overrun": OverrunSettings,
    "run.companion": CompanionSettings,
    "telemetry": TelemetrySettings, "control": ControlSettings,
    "control.curve": CurveServer,
    "plant": PlantSettings, "plant.identified": IdentifiedParams, "plant.arm": ArmParams,
    "plant.state_space": StateSpaceParams, "plant.state_space.joints.NAME": StateSpaceJoint,
    "driver": DriverSettings, "driver.inprocess.sensors": InProcessSensors,
    "driver.inprocess.output": InProcessOutput, "driver.daq": DaqParams,
    "driver.daq.curve": CurveClient, "driver.comedi": ComediParams,
    "driver.can": CanParams, "driver.can.joints.joint1": vesc.JointDrive,
    "rig": RigSettings, "rig.joints.NAME": JointWiring,
    "emulator": EmulatorSettings, "emulator.card": CardSettings, "emulator.truth": TruthSettings,
    "emulator.can": DriveParams, "emulator.can.joints.joint1": DriveSetup,
    "controller": RigControllerSettings,
    "controller.computed_torque": computed_torque.ComputedTorqueSettings,
    "joints.NAME": JointSettings, "joints.NAME.actuator": ActuatorSettings,
    "joints.NAME.limits": JointLimits,
    "joints.NAME.controller": ControllerSettings,
    "joints.NAME.controller.rac": rac.RacParams,
    "joints.NAME.controller.rac.lyapunov": rac.LyapunovSettings,
    "joints.NAME.controller.pid": pid.PidParams,
    "joints.NAME.controller.pd_gravity": pid.PdGravityParams,
    "joints.NAME.controller.pd": pd.PdSettings,
    "joints.NAME.reference": signals.SignalSettings,
    **{f"signal.{kind}": cls for kind, cls in signals.KEYS.items()},
    "identify": IdentifySettings,
}


def reference(tables: list[str] | None = None) -> str:
    """The key reference of ``tables`` (all by default) as TOML, a blank line between them:
    each key at its default, its doc, bounds and choices as a comment. An unknown name raises
    KeyError with the known ones."""
    names = tables or list(TABLES)
    unknown = [n for n in names if n not in TABLES]
    if unknown:
        raise KeyError(f"no declared table {unknown[0]!r} (one of {', '.join(TABLES)})")
    return "\n\n".join(key_reference(name, TABLES[name]) for name in names)
