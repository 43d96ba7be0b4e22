"""Defaults written once: the tables whose keys are declared as dataclass fields (default,
bounds, doc) are read from that declaration, the README's key reference is generated from it,
and where a parser still spells a default, it is the dataclass's."""

from __future__ import annotations

import copy
import dataclasses
import tomllib

import pytest
from runs import CONFIGS, ROOT

from rtloop.config import ControlSettings, TelemetrySettings, load_config
from rtloop.control import rac
from rtloop.errors import ConfigError
from rtloop.run_settings import OverrunSettings, RealtimeSettings, RunSettings, parse_run
from rtloop.settings import Section, declared_keys, key_reference, read_settings, setting

TABLES = {"run": RunSettings, "run.realtime": RealtimeSettings, "run.overrun": OverrunSettings,
          "telemetry": TelemetrySettings, "control": ControlSettings}


@pytest.mark.parametrize("table", TABLES)
def test_the_readme_key_reference_is_generated_from_the_declarations(table):
    block = key_reference(table, TABLES[table])
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert block in readme, f"README.md: paste this block for [{table}]:\n{block}"


@pytest.mark.parametrize("table", TABLES)
def test_the_key_reference_reads_back_as_the_defaults(table):
    cls = TABLES[table]
    data = tomllib.loads(key_reference(table, cls))
    for part in table.split("."):
        data = data[part]
    defaults = {name: f.default for name, f in declared_keys(cls).items()
                if f.default is not dataclasses.MISSING}
    data = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
    assert data == defaults and data  # every declared default, nothing else


@pytest.mark.parametrize("cls", [RealtimeSettings, OverrunSettings, TelemetrySettings,
                                 ControlSettings])
def test_an_empty_table_reads_as_the_dataclass_defaults(cls):
    assert read_settings(cls, Section({}, "t.toml", "t")) == cls()


def test_run_reads_its_declared_defaults_and_bounds():
    run = parse_run(Section({"duration": 1.0}, "t.toml", "run"))
    assert run == RunSettings(duration=1.0)
    assert run.period == 0.005 and run.realtime == RealtimeSettings()
    with pytest.raises(ConfigError, match=r"run\.duration: missing \(required\)"):
        parse_run(Section({}, "t.toml", "run"))
    with pytest.raises(ConfigError, match=r"run\.realtime\.priority: must be <= 99 \(got 100\)"):
        parse_run(Section({"duration": 1.0, "realtime": {"priority": 100}}, "t.toml", "run"))
    with pytest.raises(ConfigError, match=r"run\.overrun\.policy: must be one of"):
        parse_run(Section({"duration": 1.0, "overrun": {"policy": "ignore"}}, "t.toml", "run"))
    with pytest.raises(ConfigError, match=r"run\.overrun\.typo"):
        parse_run(Section({"duration": 1.0, "overrun": {"typo": 1}}, "t.toml", "run"))


def test_a_declared_key_keeps_its_type_and_bounds():
    @dataclasses.dataclass(frozen=True)
    class Table:
        rate: float = setting(1.0, "Hz", gt=0.0, le=10.0)
        count: int = setting(2, "n", ge=1)
        name: str = setting("a", "one", choices=("a", "b"))
        on: bool = setting(True, "switch")

    assert read_settings(Table, Section({"rate": 3}, "t.toml")) == Table(rate=3.0)
    for data, problem in (({"rate": 0.0}, "rate: must be > 0"), ({"rate": 11}, "rate: must be <="),
                          ({"count": 0}, "count: must be >= 1"), ({"count": 1.5}, "an integer"),
                          ({"name": "c"}, "name: must be one of"), ({"on": 1}, "true or false")):
        with pytest.raises(ConfigError, match=problem):
            read_settings(Table, Section(data, "t.toml"))


def test_the_rac_parser_defaults_are_the_dataclass_defaults():
    """RacParams once said antiwindup_gain = 0.0 while the parser said 20.0."""
    config = load_config(CONFIGS / "step.toml")
    table = copy.deepcopy(config.raw["joints"]["joint1"]["controller"])
    for name in ("saturation", "antiwindup_gain"):
        table["rac"].pop(name, None)
    params = rac.parse(Section(table, "t.toml", "controller"), config.run.period)
    defaults = {f.name: f.default for f in dataclasses.fields(rac.RacParams)}
    for name in ("saturation", "antiwindup_gain"):
        assert getattr(params, name) == defaults[name]
