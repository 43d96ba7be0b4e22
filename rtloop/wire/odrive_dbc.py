"""rtloop's DBC of ODrive's CAN Simple frames, for given node ids:
``python -m rtloop.wire.odrive_dbc --id N``.

Written from the firmware (fw-v0.5.6 ``can_simple.cpp``: each callback's ``can_getSignal`` /
``can_setSignal`` start bit, length and type; the units of ``odrive-interface.yaml``), not from
the project's own ``tools/odrive-cansimple.dbc``, which labels Set_Input_Vel's Input_Vel "rev"
and Input_Torque_FF "rev/s" (the firmware: ``input_vel_`` in turn/s, ``input_torque_`` in N m).
Floats are IEEE 754 singles (``SIG_VALTYPE_ ... : 1``), all little-endian; "rev" is a motor
turn. Each frame has the length rtloop sends or the firmware answers with; a Get_ request (no
data) shares its answer's id and does not decode. The shipped ``rtloop/wire/odrive.dbc`` is
``dbc_text([0])`` (a test keeps them equal).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from rtloop.system import options
from rtloop.wire import odrive as od
from rtloop.wire.dbc_file import write_dbc

HOST = "RTLOOP"
F32, I32, U32, I16, U8, BIT, U64 = "f32", "i32", "u32", "i16", "u8", "bit", "u64"

# command, length, sent by the axis, signals: (name, start bit, kind, scale, unit)
_FRAMES = (
    (od.HEARTBEAT, 8, True, (("Axis_Error", 0, U32, 1, ""), ("Axis_State", 32, U8, 1, ""),
                             ("Motor_Error_Flag", 40, BIT, 1, ""),
                             ("Encoder_Error_Flag", 48, BIT, 1, ""),
                             ("Controller_Error_Flag", 56, BIT, 1, ""),
                             ("Trajectory_Done_Flag", 63, BIT, 1, "")),),
    (od.ESTOP, 0, False, ()),
    (od.GET_MOTOR_ERROR, 8, True, (("Motor_Error", 0, U64, 1, ""),)),
    (od.GET_ENCODER_ERROR, 8, True, (("Encoder_Error", 0, U32, 1, ""),)),
    (od.SET_AXIS_NODE_ID, 4, False, (("Axis_Node_ID", 0, U32, 1, ""),)),
    (od.SET_AXIS_STATE, 4, False, (("Axis_Requested_State", 0, U32, 1, ""),)),
    (od.GET_ENCODER_ESTIMATES, 8, True, (("Pos_Estimate", 0, F32, 1, "rev"),
                                         ("Vel_Estimate", 32, F32, 1, "rev/s"))),
    (od.GET_ENCODER_COUNT, 8, True, (("Shadow_Count", 0, I32, 1, "counts"),
                                     ("Count_In_CPR", 32, I32, 1, "counts"))),
    (od.SET_CONTROLLER_MODE, 8, False, (("Control_Mode", 0, I32, 1, ""),
                                        ("Input_Mode", 32, I32, 1, ""))),
    (od.SET_INPUT_POS, 8, False, (("Input_Pos", 0, F32, 1, "rev"),
                                  ("Vel_FF", 32, I16, 0.001, "rev/s"),
                                  ("Torque_FF", 48, I16, 0.001, "Nm"))),
    (od.SET_INPUT_VEL, 8, False, (("Input_Vel", 0, F32, 1, "rev/s"),
                                  ("Input_Torque_FF", 32, F32, 1, "Nm"))),
    (od.SET_INPUT_TORQUE, 4, False, (("Input_Torque", 0, F32, 1, "Nm"),)),
    (od.SET_LIMITS, 8, False, (("Velocity_Limit", 0, F32, 1, "rev/s"),
                               ("Current_Limit", 32, F32, 1, "A"))),
    (od.GET_IQ, 8, True, (("Iq_Setpoint", 0, F32, 1, "A"), ("Iq_Measured", 32, F32, 1, "A"))),
    (od.REBOOT, 0, False, ()),
    (od.GET_BUS_VOLTAGE_CURRENT, 8, True, (("Bus_Voltage", 0, F32, 1, "V"),
                                           ("Bus_Current", 32, F32, 1, "A"))),
    (od.CLEAR_ERRORS, 0, False, ()),
    (od.SET_POS_GAIN, 4, False, (("Pos_Gain", 0, F32, 1, "(rev/s)/rev"),)),
    (od.SET_VEL_GAINS, 8, False, (("Vel_Gain", 0, F32, 1, "Nm/(rev/s)"),
                                  ("Vel_Integrator_Gain", 32, F32, 1, "Nm/rev"))),
    (od.GET_CONTROLLER_ERROR, 8, True, (("Controller_Error", 0, U32, 1, ""),)),
)
_BITS = {F32: (32, "-"), I32: (32, "-"), U32: (32, "+"), I16: (16, "-"), U8: (8, "+"),
         BIT: (1, "+"), U64: (64, "+")}
_RANGES = {F32: ("-3.4e+38", "3.4e+38"), I32: ("-2147483648", "2147483647"),
           U32: ("0", "4294967295"), U8: ("0", "255"), BIT: ("0", "1"),
           U64: ("0", "18446744073709551615")}
_VALUES = {"Axis_State": od.AXIS_STATES, "Axis_Requested_State": od.AXIS_STATES,
           "Control_Mode": od.CONTROL_MODES, "Input_Mode": od.INPUT_MODES}


def dbc_text(node_ids: Sequence[int]) -> str:
    """The DBC of the axes ``node_ids`` (0..63)."""
    ids = list(dict.fromkeys(node_ids))
    if not ids or any(not 0 <= i <= od.MAX_NODE_ID for i in ids):
        raise ValueError("node ids are 0..63")
    nodes = " ".join([HOST] + [f"ODRIVE_AXIS_{i}" for i in ids])
    out = ['VERSION "rtloop ODrive CAN Simple 1"', "", "", "NS_ :", "", "", "BS_:", "",
           f"BU_: {nodes}", "", ""]
    floats, values = [], []
    for nid in ids:
        axis = f"ODRIVE_AXIS_{nid}"
        for cmd, length, from_axis, signals in _FRAMES:
            frame = od.frame_id(nid, cmd)
            sender, receiver = (axis, HOST) if from_axis else (HOST, axis)
            out.append(f"BO_ {frame} Axis{nid}_{od.COMMANDS[cmd]}: {length} {sender}")
            for name, start, kind, scale, unit in signals:
                bits, sign = _BITS[kind]
                if kind == I16:
                    lo, hi = f"{-32768 * scale:g}", f"{32767 * scale:g}"
                else:
                    lo, hi = _RANGES[kind]
                out.append(f" SG_ {name} : {start}|{bits}@1{sign} ({scale:g},0) [{lo}|{hi}] "
                           f"\"{unit}\" {receiver}")
                if kind == F32:
                    floats.append(f"SIG_VALTYPE_ {frame} {name} : 1;")
                if name in _VALUES:
                    table = " ".join(f'{v} "{n}"' for v, n in _VALUES[name].items())
                    values.append(f"VAL_ {frame} {name} {table} ;")
            out.append("")
    comment = ('CM_ "ODrive CAN Simple (fw-v0.5.6 can_simple.cpp) for axis node id(s) '
               f"{', '.join(map(str, ids))}: 11-bit ids node_id << 5 | cmd_id, little-endian; "
               "Set_Input_Vel is Input_Vel (rev/s) then Input_Torque_FF (Nm), as the firmware "
               'reads it.";')
    return "\n".join(out + [comment, *values, *floats]) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m rtloop.wire.odrive_dbc",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--id", type=options.number(int, 0, 63), action="append", required=True,
                        metavar="N", dest="ids", help="an axis's node id, 0..63 (repeatable)")
    parser.add_argument("--out", metavar="FILE.dbc", help="where to write it (- for stdout)")
    args = parser.parse_args(argv)
    return write_dbc(lambda: dbc_text(args.ids), args.out, "odrive", args.ids, "odrive_dbc")


if __name__ == "__main__":
    sys.exit(main())
