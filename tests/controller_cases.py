"""Test helper: one config per controller kind (the RAC with both weight forms and two orders),
from configs/step.toml."""

from __future__ import annotations

from runs import CONFIGS

from rtloop.config.schema import Config, parse_config
from rtloop.settings.declare import read_toml


def step_config(kind: str, table: dict | None = None, joint_extra: dict | None = None,
                extra: dict | None = None) -> Config:
    """configs/step.toml with the joint's controller kind set (and its table replaced), its
    keys ``joint_extra`` (None: removed) and the top-level tables ``extra`` laid over it."""
    data = read_toml(CONFIGS / "step.toml")
    data["run"]["clock"] = "lockstep"
    data.setdefault("driver", {})["kind"] = "inprocess"
    data.setdefault("telemetry", {})["enabled"] = False
    joint = data["joints"]["joint1"]
    joint["controller"]["kind"] = kind
    if table is not None:
        joint["controller"][kind] = table
    joint.setdefault("limits", {"position": 3.0, "speed": 50.0})  # so that they are walked too
    for key, value in (joint_extra or {}).items():
        if value is None:
            joint.pop(key, None)
        else:
            joint[key] = value
    for name, table_extra in (extra or {}).items():
        data[name] = {**data.get(name, {}), **table_extra}
    return parse_config(data, str(CONFIGS / "step.toml"))


# A joint whose drive closes its own position loop (the in-process arm's emulated drive): the
# forward kind outputs the reference as a position.
POSITION_JOINT = {"vmax": None, "actuator": {"command": "position", "max": 1.5},
                  "limits": {"position": 3.0, "speed": 50.0}}
IN_PROCESS_ARM = {"driver": {"kind": "inprocess"}, "plant": {"kind": "arm"}}


LYAPUNOV_P2 = {"p": 2, "b": [0.0, 0.0], "mu_initial": [1.0, 1.0], "mu_proportional": [0.0, 0.0],
               "mu_integral": [0.1, 0.1], "mu0_initial": [1.34, 1e-3],
               "mu0_proportional": [0.05, 1e-4], "mu0_integral": [0.05, 1e-4],
               "lyapunov": {"alpha": [50.0, 24.0], "alpha0": [35.0, 10.0]}}

CASES = {  # every kind, the RAC with both of its weight forms and two orders
    "rac": lambda: step_config("rac"),
    "rac_lyapunov_p2": lambda: step_config("rac", LYAPUNOV_P2),
    "without_rac": lambda: step_config("without_rac"),
    "pid": lambda: step_config("pid", {"kp": 64.0, "ki": 120.0, "kd": 16.0,
                                       "antiwindup": "back_calculation", "tracking_gain": 2.0,
                                       "derivative": "tacho", "derivative_cutoff_hz": 20.0,
                                       "gravity_voltage": 0.0}),
    "pd_gravity": lambda: step_config("pd_gravity"),
    "pd": lambda: step_config("pd", {"kp": 120.0, "kd": 0.5, "hold": 0.05}),
    "forward": lambda: step_config("forward", {}, POSITION_JOINT, IN_PROCESS_ARM),
}
