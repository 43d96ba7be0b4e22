"""The DBC of the CANopen frames rtloop's CiA 402 master puts on the bus and reads back, for given
node ids and mode: ``python -m rtloop.wire.cia402_dbc --id N [--mode csv|csp|cst]``.

A DBC names each frame by its full COB-ID, and the PDOs' COB-IDs carry the node id (0x180,
0x200, 0x280 + node id, :mod:`rtloop.wire.cia402`), as do EMCY (0x80 +) and the heartbeat (0x700
+); RPDO1's target depends on the mode. The shipped ``rtloop/wire/cia402.dbc`` is
``dbc_text([1], CYCLIC_SYNCHRONOUS_VELOCITY)`` (a test keeps them equal). Every payload is
little-endian (CANopen), every id 11-bit. SDO frames are not described (a multiplexed protocol:
read them with a CANopen tool).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from rtloop.system import options
from rtloop.wire import cia402 as co
from rtloop.wire.dbc_file import write_dbc

HOST = "RTLOOP"
MODE_NAMES = {"csp": co.CYCLIC_SYNCHRONOUS_POSITION, "csv": co.CYCLIC_SYNCHRONOUS_VELOCITY,
              "cst": co.CYCLIC_SYNCHRONOUS_TORQUE}
_NAMES = {co.CONTROLWORD: ("controlword", ""), co.TARGET_POSITION: ("target_position", "inc"),
          co.TARGET_VELOCITY: ("target_velocity", "inc/s"),
          co.TARGET_TORQUE: ("target_torque", "per mille"),
          co.STATUSWORD: ("statusword", ""), co.POSITION_ACTUAL: ("position_actual", "inc"),
          co.VELOCITY_ACTUAL: ("velocity_actual", "inc/s"),
          co.TORQUE_ACTUAL: ("torque_actual", "per mille")}


def _signal(name: str, start: int, bits: int, signed: bool, unit: str, receiver: str) -> str:
    lo, hi = ((-(2 ** (bits - 1)), 2 ** (bits - 1) - 1) if signed else (0, 2**bits - 1))
    return (f" SG_ {name} : {start}|{bits}@1{'-' if signed else '+'} (1,0) [{lo}|{hi}] "
            f"\"{unit}\" {receiver}")


def dbc_text(node_ids: Sequence[int], mode: int = co.CYCLIC_SYNCHRONOUS_VELOCITY) -> str:
    """The DBC of the drives ``node_ids`` (1..127) driven in ``mode`` (8, 9, 10)."""
    ids = list(dict.fromkeys(node_ids))
    if not ids or any(not 1 <= i <= 127 for i in ids):
        raise ValueError("node ids are 1..127")
    if mode not in co.MODES:
        raise ValueError(f"mode {mode}: 8, 9 or 10")
    nodes = " ".join([HOST] + [f"DRIVE_{i}" for i in ids])
    out = ['VERSION "rtloop CiA 402 1"', "", "", "NS_ :", "", "", "BS_:", "", f"BU_: {nodes}",
           "", "", f"BO_ {co.NMT} NMT: 2 {HOST}",
           _signal("command", 0, 8, False, "", "Vector__XXX"),
           _signal("node_id", 8, 8, False, "", "Vector__XXX"), "",
           f"BO_ {co.SYNC} SYNC: 0 {HOST}", ""]
    values = [f'VAL_ {co.NMT} command 1 "start" 2 "stop" 128 "pre-operational" '
              '129 "reset node" 130 "reset communication" ;']
    comments = [f'CM_ "CANopen frames of rtloop\'s CiA 402 master (CiA 301, CiA 402-2) for node '
                f"id(s) {', '.join(map(str, ids))} in mode {mode} ({co.MODES[mode].lower()}): "
                "RPDO1 the controlword and the target, TPDO1 the statusword and the position, "
                "TPDO2 the velocity and the torque, all synchronous (each SYNC); EMCY and the "
                'heartbeat. Units: encoder increments, increments/s, per mille of 0x6076.";']
    for nid in ids:
        drive = f"DRIVE_{nid}"
        for pdo in co.cyclic_mapping(mode):
            sender, receiver = (HOST, drive) if pdo.receive else (drive, HOST)
            name = f"{'RPDO' if pdo.receive else 'TPDO'}{pdo.number}_{nid}"
            size = sum(bits for _, _, bits, _ in pdo.objects) // 8
            out.append(f"BO_ {pdo.cob_id(nid)} {name}: {size} {sender}")
            start = 0
            for index, _, bits, signed in pdo.objects:
                signal, unit = _NAMES[index]
                out.append(_signal(signal, start, bits, signed, unit, receiver))
                start += bits
            out.append("")
        out += [f"BO_ {co.EMCY + nid} EMCY_{nid}: 8 {drive}",
                _signal("error_code", 0, 16, False, "", HOST),
                _signal("error_register", 16, 8, False, "", HOST),
                _signal("manufacturer", 24, 40, False, "", HOST), "",
                f"BO_ {co.HEARTBEAT + nid} HEARTBEAT_{nid}: 1 {drive}",
                _signal("nmt_state", 0, 7, False, "", HOST), ""]
        codes = " ".join(f'{code} "{text}"' for code, text in co.ERROR_CODES.items())
        values.append(f"VAL_ {co.EMCY + nid} error_code {codes} ;")
        states = " ".join(f'{code} "{name}"' for code, name in co.NMT_STATES.items())
        values.append(f"VAL_ {co.HEARTBEAT + nid} nmt_state {states} ;")
    return "\n".join(out + ["", *comments, *values]) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m rtloop.wire.cia402_dbc",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--id", type=options.number(int, 1, 127), action="append", required=True,
                        metavar="N", dest="ids", help="a drive's node id, 1..127 (repeatable)")
    parser.add_argument("--mode", choices=sorted(MODE_NAMES), default="csv")
    parser.add_argument("--out", metavar="FILE.dbc", help="where to write it (- for stdout)")
    args = parser.parse_args(argv)
    return write_dbc(lambda: dbc_text(args.ids, MODE_NAMES[args.mode]), args.out,
                     f"cia402_{args.mode}", args.ids, "cia402_dbc")


if __name__ == "__main__":
    sys.exit(main())
