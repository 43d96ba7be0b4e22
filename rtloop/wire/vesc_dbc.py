"""The DBC of the VESC frames rtloop uses, for any controller ids: ``rtloop dbc --id N``.

A DBC names each frame by its full id, and a VESC id carries the drive's controller id
(``packet << 8 | controller_id``, :mod:`rtloop.wire.vesc`), so a DBC is written for given drives
and host: ``rtloop dbc --id 1 --id 2 --out vesc_1_2.dbc``. The shipped ``rtloop/wire/vesc.dbc`` is
``dbc_text([1])`` (a test keeps them equal). Every id carries the DBC's extended-frame bit
(0x80000000): all VESC frames are 29-bit, including SET_DUTY and SET_CURRENT whose ids are
below 0x800.

cantools' CLI (``cantools decode``, 45.x) looks an id up as a standard frame when it is
<= 0x7FF, whatever candump printed, so SET_DUTY and SET_CURRENT come out "Unknown frame id";
marking candump's extended ids (8 hex digits; a VESC uses none of bits 29-31) with that bit
makes them decode (:data:`CANDUMP_DECODE`, the VESC how-to shows it).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from rtloop.system import options
from rtloop.wire import vesc
from rtloop.wire.dbc_file import write_dbc

EXTENDED = 0x80000000
HOST = "RTLOOP"
# candump's default lines ("  can0  00000001   [4]  00 00 C3 50"): extended ids get the DBC's bit.
SED_MARK_EXTENDED = r"sed -E 's/^( *[^ ]+ +)0([0-9A-F]{7}) /\18\2 /'"
CANDUMP_DECODE = f"candump can0 | {SED_MARK_EXTENDED} | cantools decode rtloop/wire/vesc.dbc"

# name, packet, length, sender is the drive, signals:
# (name, start bit (big-endian, DBC numbering), bits, signed, scale, min, max, unit)
_FRAMES = (
    ("SET_DUTY", vesc.SET_DUTY, 4, False, (
        ("duty", 7, 32, True, 1e-5, -1, 1, ""),)),
    ("SET_CURRENT", vesc.SET_CURRENT, 4, False, (
        ("current", 7, 32, True, 1e-3, -1000, 1000, "A"),)),
    ("STATUS", vesc.STATUS, 8, True, (
        ("erpm", 7, 32, True, 1, -2147483648, 2147483647, "erpm"),
        ("current", 39, 16, True, 0.1, -3276.8, 3276.7, "A"),
        ("duty", 55, 16, True, 0.001, -1, 1, ""))),
    ("STATUS_4", vesc.STATUS_4, 8, True, (
        ("temp_fet", 7, 16, True, 0.1, -3276.8, 3276.7, "degC"),
        ("temp_motor", 23, 16, True, 0.1, -3276.8, 3276.7, "degC"),
        ("current_in", 39, 16, True, 0.1, -3276.8, 3276.7, "A"),
        ("pid_pos", 55, 16, True, 0.02, 0, 360, "deg"))),
    ("PING", vesc.PING, 1, False, (
        ("sender_id", 7, 8, False, 1, 0, 255, ""),)),
    ("STATUS_5", vesc.STATUS_5, 8, True, (
        ("tachometer", 7, 32, True, 1, -2147483648, 2147483647, "steps"),
        ("v_in", 39, 16, True, 0.1, 0, 3276.7, "V"),
        ("reserved", 55, 16, True, 1, -32768, 32767, ""))),
)

_SIGNAL_COMMENTS = {
    "erpm": "Electrical RPM: the motor's RPM times its pole pairs (mc_interface_get_rpm).",
    "pid_pos": "mc_interface_get_pid_pos_now: with an encoder its angle, without one (hall, "
               "sensorless) the rotor's electrical phase; divided by p_pid_ang_div, minus "
               "p_pid_offset, modulo 360 degrees.",
    "tachometer": "Signed count of 60-degree electrical steps since the drive's boot, 6 per "
                  "electrical revolution (6 x pole pairs per motor turn); 0 on a brushed motor.",
}


def _number(x: float) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def dbc_text(controller_ids: Sequence[int], host_id: int = vesc.CanLink.host_id) -> str:
    """The DBC of the drives ``controller_ids`` talking to the host ``host_id``."""
    ids = list(dict.fromkeys(controller_ids))
    if not ids or any(not 0 <= i <= 254 for i in ids) or not 0 <= host_id <= 254:
        raise ValueError("controller ids and the host id are 0..254")
    if host_id in ids:
        raise ValueError(f"the host id {host_id} is also a controller id")
    nodes = " ".join([HOST] + [f"VESC_{i}" for i in ids])
    out = ['VERSION "rtloop VESC CAN 2"', "", "", "NS_ :", "", "", "BS_:", "",
           f"BU_: {nodes}", "", ""]
    comments = []
    for cid in ids:
        node = f"VESC_{cid}"
        for name, packet, length, from_drive, signals in _FRAMES:
            frame = EXTENDED | vesc.frame_id(packet, cid)
            sender, receiver = (node, HOST) if from_drive else (HOST, node)
            out.append(f"BO_ {frame} VESC_{name}_{cid}: {length} {sender}")
            for sig, start, bits, signed, scale, lo, hi, unit in signals:
                out.append(f" SG_ {sig} : {start}|{bits}@0{'-' if signed else '+'} "
                           f"({_number(scale)},0) [{_number(lo)}|{_number(hi)}] \"{unit}\" "
                           f"{receiver}")
                if sig in _SIGNAL_COMMENTS:
                    comments.append(f'CM_ SG_ {frame} {sig} "{_SIGNAL_COMMENTS[sig]}";')
            out.append("")
        comments.append(f'CM_ BO_ {EXTENDED | vesc.frame_id(vesc.PING, cid)} "PING to drive '
                        f'{cid}; it answers with a PONG addressed to sender_id.";')
    pong = EXTENDED | vesc.frame_id(vesc.PONG, host_id)
    out.append(f"BO_ {pong} VESC_PONG_{host_id}: 2 VESC_{ids[0]}")
    out.append(f' SG_ controller_id : 7|8@0+ (1,0) [0|255] "" {HOST}')
    out.append(f' SG_ hw_type : 15|8@0+ (1,0) [0|255] "" {HOST}')
    out += ["", ""]
    out.append(f'CM_ "VESC motor controller CAN frames (vedderb/bldc comm_can.c, datatypes.h) as '
               f"rtloop uses them, for controller id(s) {', '.join(map(str, ids))} and host id "
               f"{host_id} (rtloop dbc --id N for others): 29-bit extended ids, packet << 8 | "
               "controller_id, big-endian payloads. The firmware truncates when it scales a "
               'value; decoders round.";')
    out.append(f'CM_ BO_ {pong} "PONG to host id {host_id} (packet 18); controller_id is the id '
               'the PING was sent to (255 for a broadcast PING).";')
    out += comments
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="rtloop dbc", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--id", type=options.number(int, 0, 254), action="append", required=True,
                        metavar="N", dest="ids",
                        help="a drive's controller id, 0..254 (repeatable)")
    parser.add_argument("--host-id", type=options.number(int, 0, 255),
                        default=vesc.CanLink.host_id,
                        help="the host's id in PING frames (default %(default)s, [driver.can] "
                             "host_id)")
    parser.add_argument("--out", metavar="FILE.dbc",
                        help="where to write it (default vesc_<ids>.dbc; - for stdout)")


def run(args: argparse.Namespace) -> int:
    return write_dbc(lambda: dbc_text(args.ids, args.host_id), args.out, "vesc", args.ids,
                     "rtloop dbc")


if __name__ == "__main__":
    sys.exit(main())
