"""The signal interface, enforced with the plugin author's kit (rtloop.testing.check_signal)
on every built-in signal kind, in each of its forms."""

from __future__ import annotations

import pytest

from rtloop.settings.registry import SIGNALS
from rtloop.testing import check_signal

TABLES = [
    {"kind": "hold", "value": -0.3},
    {"kind": "step", "time": 0.5, "initial": 0.1, "final": 0.4},
    {"kind": "steps", "times": [1.0, 2.0, 3.0], "values": [0.1, -0.2, 0.3], "initial": 0.05},
    {"kind": "steps", "times": [4.0, 10.0, 16.0], "values": [20.0, -10.0, 5.0]},  # (65)
    {"kind": "ramp", "slope": 0.1, "start": 1.0, "stop": 3.0, "initial": 0.1},
    {"kind": "ramp", "slope": -0.1},  # for ever: stop = inf in its numbers
    {"kind": "sine", "amplitude": 0.2, "frequency": 0.5, "phase": 0.1, "offset": 0.1,
     "start": 1.0},
    {"kind": "cycloid", "distance": 1.5707963267948966, "duration": 10.0},  # (66)
    {"kind": "table", "points": [[0.0, 0.1], [1.0, 0.3], [2.5, -0.2]]},
    {"kind": "table", "points": [[0.0, 0.1], [1.0, 0.3]], "interpolation": "hold"},
]


def test_every_kind_is_checked():
    assert {t["kind"] for t in TABLES} == set(SIGNALS.builtins)


@pytest.mark.parametrize("table", TABLES, ids=lambda t: t["kind"])
def test_every_signal_passes_the_plugin_authors_kit(table):
    keys = {k: v for k, v in table.items() if k != "kind"}
    check_signal(SIGNALS.load(table["kind"]), keys, horizon=20.0)
