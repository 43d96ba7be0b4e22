"""What a joint may be called: a name that stays itself in every export and clashes with none.

A joint's name becomes a MATLAB struct in ``rtloop export --mat`` (``joint1.position``), a map
in each telemetry message (``msg["joint1"]``), an MCAP/Foxglove topic (``/joint1``) and the
prefix of the run log's columns (``joint1.error``). So it must be a MATLAB identifier (a letter,
then letters, digits or ``_``, at most 63 characters), it must not be one of the names those
exports use beside the joints (a joint called ``t`` or ``data`` would silently overwrite the
time vector or the data matrix), and it must not shadow an Octave/MATLAB function or constant
that a user's script is likely to call after ``load run.mat`` (``columns``, ``plot``, ``pi``).
"""

from __future__ import annotations

import keyword
import re

IDENTIFIER = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,62}")

# The names the exports and the telemetry messages use beside the joints.
EXPORT_NAMES = frozenset({
    "t", "seq", "data", "column_names", "period", "config_file", "started", "truncated",
    "header_json", "events", "stamp", "run_start", "layout", "decimation", "timing",
})

# Octave/MATLAB keywords, constants and common functions a joint name must not shadow.
MATLAB_NAMES = frozenset("""
break case catch classdef continue else elseif end for function global if otherwise parfor
persistent return spmd switch try while
ans e eps i j inf Inf nan NaN NA pi true false realmax realmin intmax intmin flintmax
abs all any axis beep cat ceil cell char clc clear clock close columns cos cumsum date diff
disp double eig error exist exp eye figure find fix floor format grid hold imag image input
int8 int16 int32 int64 interp1 isempty length line linspace load log log10 lsim max mean
median min mod more norm numel ones path plot print prod rand randn real rem rows run save
sin single size sort sqrt std step struct subplot sum table tan text tf ss tic time title toc
uint8 uint16 uint32 uint64 var version who whos xlabel ylabel zeros legend exit quit home
""".split())


def joint_name_problem(name: str) -> str | None:
    """Why ``name`` cannot name a joint, or None if it can."""
    if not IDENTIFIER.fullmatch(name):
        return ("must be an identifier: a letter, then letters, digits or _ "
                "(at most 63), as MATLAB, Foxglove and PlotJuggler show it")
    if name in EXPORT_NAMES:
        return f"is a name the exports use beside the joints ({', '.join(sorted(EXPORT_NAMES))})"
    if name in MATLAB_NAMES or keyword.iskeyword(name):
        return "would shadow an Octave/MATLAB built-in of the same name after `load run.mat`"
    return None
