"""The Python API of a run: :func:`run`, :class:`RunResult` and :func:`load_config`, exported
as ``rtloop.run``, ``rtloop.RunResult`` and ``rtloop.load_config``.

``rtloop.run(config)`` is ``rtloop run CONFIG`` from Python: the same session
(:class:`rtloop.runner.session.RunSession`: the driver, the clock, the loop, and the companion
process when a log, telemetry or the control channel is asked for), the same safe stop and exit
codes. ``config`` is a config file's path or a dict of the same tables (what ``tomllib.load``
gives for a file); a dict goes through everything a file does, its companion and emulator
processes included (they get it as TOML). Paths a dict config names (a ``table`` CSV, a model
file, ``rig.include``) are relative to the current directory, as a file's are to its folder.

The rows a run produced are returned in memory (every tick's row, 8 bytes a value), the
columns of the run log and of ``rtloop export --csv``, bit for bit what the log holds.
"""

from __future__ import annotations

import json
import os
from array import array
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rtloop.errors import ConfigError, ExitCode

if TYPE_CHECKING:
    import pandas

    from rtloop.config.schema import Config

DICT_CONFIG = "<dict>"  # the "file" a dict config's messages name


def load_config(config: str | os.PathLike[str] | Mapping[str, Any],
                overrides: Sequence[str] = ()) -> Config:
    """The validated config of a file (its path) or of a dict of its tables, with the
    ``dotted.key=value`` overrides of ``--set`` applied. Raises :class:`rtloop.ConfigError`
    naming the file (``<dict>`` for a dict) and the key."""
    from rtloop.config import schema
    from rtloop.settings.declare import MAX_DEPTH, apply_overrides, depth

    if isinstance(config, Mapping):
        if depth(dict(config)) > MAX_DEPTH:
            raise ConfigError(DICT_CONFIG, "", f"nested deeper than {MAX_DEPTH} tables or "
                                               "arrays: not a config")
        return schema.parse_config(apply_overrides(dict(config), overrides, DICT_CONFIG),
                                   DICT_CONFIG)
    if not isinstance(config, (str, os.PathLike)):
        raise TypeError(f"a config is a path or a dict (got {type(config).__name__})")
    return schema.load_config(Path(os.fspath(config)), overrides)


@dataclass(frozen=True)
class RunResult:
    """How a run of :func:`run` ended, and what it recorded.

    ``exit_code`` is the code ``rtloop run`` exits with (:class:`rtloop.ExitCode`, 0: the
    trajectory ran to its end) and ``message`` why; ``summary`` the ``--summary`` JSON as a
    dict; ``columns`` and ``rows`` every tick's values (a 2-D float64 array, one row per tick
    that ran, the run log's and the CSV export's columns); ``log`` the run log's path (None
    without one); ``warnings`` what ``rtloop run`` says on stderr before and after the run.
    """

    exit_code: ExitCode
    message: str
    summary: dict[str, Any]
    columns: list[str]
    rows: np.ndarray
    log: Path | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Whether the trajectory ran to its end."""
        return self.exit_code == ExitCode.OK

    def column(self, name: str) -> np.ndarray:
        """One column of :attr:`rows` by name (``"joint1.position"``); KeyError if none."""
        if name not in self.columns:
            raise KeyError(f"no column {name!r} (the columns: {', '.join(self.columns)})")
        return self.rows[:, self.columns.index(name)]

    def to_pandas(self) -> pandas.DataFrame:
        """The rows as a pandas DataFrame of the columns (pandas is not a dependency of
        rtloop: ImportError saying so when it is not installed)."""
        try:
            import pandas
        except ImportError:
            raise ImportError("RunResult.to_pandas needs pandas, which is not installed: "
                              "pip install pandas (or use .rows and .columns)") from None
        return pandas.DataFrame(self.rows, columns=self.columns)


class RowCollector:
    """A sink of the loop: every tick's row, kept as float64 values (one ``extend`` a tick)."""

    def __init__(self) -> None:
        self.values = array("d")

    def record(self, row: Sequence[float]) -> None:
        self.values.extend(row)

    def rows(self, width: int) -> np.ndarray:
        return np.frombuffer(self.values, dtype=np.float64).reshape(-1, width).copy()


def run(config: str | os.PathLike[str] | Mapping[str, Any], overrides: Sequence[str] = (),
        clock: str | None = None, *, duration: float | None = None,
        log: str | os.PathLike[str] | None = None, telemetry: str | bool | None = None,
        control: str | bool | None = None, ring_seconds: float | None = None) -> RunResult:
    """Run a config as ``rtloop run`` does; the :class:`RunResult`.

    ``config``: a config file's path, or a dict of its tables (see the module docstring);
    ``overrides``: ``dotted.key=value`` strings as ``--set`` takes them; ``clock``
    (``"lockstep"`` or ``"realtime"``) and ``duration`` (s) as ``--clock`` and ``--duration``;
    ``log``: the run log's path (none by default); ``telemetry``: publish every tick (an
    endpoint, or True for the config's or the default one); ``control``: open the run-time
    tuning channel (an endpoint, or True); ``ring_seconds`` as ``--ring-seconds``.

    A config that is not valid raises :class:`rtloop.ConfigError` (nothing started); a run
    that cannot start (an endpoint in use, a log that cannot be opened) raises
    :class:`rtloop.runner.session.StartError`, whose ``exit_code`` is the CLI's. A run that
    started returns, however it ended: a fault is its ``exit_code``, after the safe stop.
    """
    from rtloop.runner import RING_SECONDS
    from rtloop.runner.session import RunSession, SessionOptions

    overrides = list(overrides)
    if clock is not None:
        overrides.append(f"run.clock={json.dumps(clock)}")
    if duration is not None:
        overrides.append(f"run.duration={float(duration)!r}")
    validated = load_config(config, overrides)
    endpoint = None
    if telemetry:
        endpoint = telemetry if isinstance(telemetry, str) else validated.telemetry.endpoint
    options = SessionOptions(log_path=Path(log) if log is not None else None,
                             telemetry=endpoint, control=control or None,
                             ring_seconds=RING_SECONDS if ring_seconds is None else ring_seconds)
    collector = RowCollector()
    with RunSession(validated, options) as session:
        session.loop.sinks.append(collector)
        result = session.run()
        warnings = list(session.warnings)
    columns = list(session.loop.columns)
    return RunResult(exit_code=ExitCode(result.exit_code), message=result.message,
                     summary=json.loads(json.dumps(result.summary)), columns=columns,
                     rows=collector.rows(len(columns)), log=options.log_path,
                     warnings=warnings)
