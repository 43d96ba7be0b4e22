"""Config fuzzing: any mutation of a shipped config either loads or is one ConfigError naming
the file and a key; never another exception, never a traceback."""

from __future__ import annotations

import copy
import math
import subprocess
import sys
import tomllib

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rtloop.config.schema import parse_config
from rtloop.errors import ConfigError
from runs import CONFIGS


def _runnable(name: str) -> bool:
    try:
        parse_config(tomllib.loads((CONFIGS / name).read_text()), name)
        return True
    except ConfigError:  # e.g. identify.toml: its [identify] table makes the run's duration
        return False


SHIPPED = sorted(p.name for p in CONFIGS.glob("*.toml") if _runnable(p.name))
BASES = {name: tomllib.loads((CONFIGS / name).read_text()) for name in SHIPPED}


def test_the_shipped_run_configs_are_all_fuzzed():
    assert {"step.toml", "step_without_rac.toml", "cycloid.toml", "two_link.toml"} <= set(SHIPPED)


def paths(table, prefix=()):
    """Every key path of a nested table."""
    for key, value in table.items():
        yield prefix + (key,)
        if isinstance(value, dict):
            yield from paths(value, prefix + (key,))


values = st.one_of(
    st.integers(min_value=-10**20, max_value=10**20),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
    st.booleans(),
    st.lists(st.one_of(st.floats(allow_nan=True), st.integers(), st.text(max_size=3)),
             max_size=5),
    st.dictionaries(st.text(max_size=6), st.integers(), max_size=3),
    # copied: a mutation that adds a key to a drawn {} must not change the constant (it grew
    # across examples, and once held itself: a RecursionError in paths())
    st.sampled_from([0, -1, 0.0, -0.005, 1e308, "", [], {}, [0.0], "nan"]).map(copy.deepcopy),
)


@st.composite
def mutated(draw):
    name = draw(st.sampled_from(SHIPPED))
    data = copy.deepcopy(BASES[name])
    for _ in range(draw(st.integers(min_value=1, max_value=3))):
        every = list(paths(data))
        if not every:
            break
        path = draw(st.sampled_from(every))
        parent = data
        for part in path[:-1]:
            parent = parent[part]
        action = draw(st.sampled_from(["replace", "delete", "unknown"]))
        if action == "replace":
            parent[path[-1]] = draw(values)
        elif action == "delete":
            del parent[path[-1]]
        else:
            target = parent[path[-1]] if isinstance(parent[path[-1]], dict) else parent
            target[draw(st.text(min_size=1, max_size=8))] = draw(values)
    return name, data


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated())
def test_a_mutated_config_loads_or_names_file_and_key(case):
    name, data = case
    try:
        config = parse_config(data, name)
    except ConfigError as exc:
        assert exc.file == name
        assert "\n" not in str(exc)
        assert str(exc).startswith(name)
        return
    # It loaded: then what it holds is sane.
    assert config.run.period > 0 and math.isfinite(config.run.period)
    assert all(j.vmax > 0 for j in config.joints)


@pytest.mark.parametrize("override, key", [
    ("run.period=-0.005", "run.period"),
    ("joints.joint1.vmax=0", "joints.joint1.vmax"),
    ("joints.joint1.controller.rac.p=0", "joints.joint1.controller.rac.p"),
    ("run.duration=\"long\"", "run.duration"),
    ("run={}", "run.duration"),
    ("joints={}", "joints"),
    ("plant.identified.den=[0, 1, 2]", "plant.identified.den"),
])
def test_the_command_line_says_one_line_and_exits_2(override, key, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "rtloop", "run",
                           str(CONFIGS / "step.toml"), "--no-log", "--set", override],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
    assert key in proc.stderr and "step.toml" in proc.stderr
