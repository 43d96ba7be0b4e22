"""The run log: every tick of a run, append-only, written by a thread of its own.

Format: a stream of msgpack objects (no pickle, nothing but maps, arrays, str and numbers):

1. a header map (:func:`run_header`): ``{"format": "rtloop-log", "version": 1, "columns":
   [...], "config": {...}, "settings": {...}, "config_file", "started", "versions": {...},
   "period", "clock", "seed", "joints"}`` (``config`` is the raw table, after overrides;
   ``settings`` what the run validated and used, every default filled in);
2. one array per tick, the values in ``columns`` order (``t`` first);
3. event maps ``{"event": "fault", "tick": k, "message": ...}`` where something happened;
4. a closing map ``{"end": {...}}`` with the run's summary.

Because every object stands alone, a log cut short by a crash or ``kill -9`` reads back up to the
last whole record (:func:`read_log` stops there and says so). The loop only puts rows on a queue
(:meth:`Recorder.record` never blocks); the writer thread packs them and hands them to the OS in
batches, so the log stays complete even when telemetry subscribers fall behind.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime as _dt
import math
import os
import platform
import queue
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

import msgpack
import numpy as np

if TYPE_CHECKING:
    from rtloop.config import Config

FORMAT = "rtloop-log"
VERSION = 1
MAX_RECORD_BYTES = 64 * 1024 * 1024  # no header or row is larger; bounds the reader's buffer
# The writer sleeps this long before each batch, so that it finds rows waiting and is not woken
# by the loop's put: a put with no thread waiting is a plain append, where waking the writer
# is a futex call and a cross-CPU wake-up (measured 30-50 us at p99 in the tick, on a VM).
BATCH_SECONDS = 0.02


def plain(value: Any) -> Any:
    """``value`` as msgpack-able plain data: dataclasses as maps, tuples as lists, anything
    else that is not a number, str, bool or None as its repr."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return repr(value)


def run_header(config: Config, columns: list[str]) -> dict[str, Any]:
    """The run log's header: columns, the raw config (as written, after ``--set``) and the
    validated settings the run uses (``settings``: every default filled in, so readers such
    as the plots need not guess one)."""
    import scipy

    import rtloop

    settings = {"run": plain(config.run), "driver_kind": config.driver_kind,
                "plant_kind": config.plant_kind,
                "joints": {j.name: {"vmax": j.vmax, "controller_kind": j.controller_kind,
                                    "controller": plain(j.controller),
                                    "position_limit": j.position_limit,
                                    "speed_limit": j.speed_limit,
                                    "plausibility": j.plausibility,
                                    "plausibility_window": j.plausibility_window}
                           for j in config.joints}}
    return {
        "format": FORMAT, "version": VERSION, "columns": columns,
        "config_file": config.file, "config": config.raw, "settings": settings,
        "started": _dt.datetime.now(_dt.UTC).isoformat(),
        "period": config.run.period, "clock": config.run.clock, "seed": config.run.seed,
        "joints": [j.name for j in config.joints],
        "versions": {"rtloop": rtloop.__version__, "python": platform.python_version(),
                     "numpy": np.__version__, "scipy": scipy.__version__,
                     "msgpack": ".".join(map(str, msgpack.version))},
    }


_STOP = object()


class Recorder:
    """Writes the run log from a queue fed by the loop (one writer thread, started by open)."""

    def __init__(self, path: str | Path, header: dict[str, Any]) -> None:
        self.path = Path(path)
        self.header = header
        self.rows_written = 0
        self.error: str | None = None
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._file: BinaryIO | None = None

    def open(self) -> None:
        """Create the file and write the header synchronously: a run whose log cannot be
        written does not start (raises OSError)."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "xb")  # noqa: SIM115 - closed by the writer thread
        self._file.write(msgpack.packb(self.header, use_bin_type=True))
        self._file.flush()
        self._thread = threading.Thread(target=self._write_loop, name="rtloop-recorder",
                                        daemon=True)
        self._thread.start()

    def record(self, row: Sequence[float]) -> None:
        """Queue one tick's row; never blocks."""
        self._queue.put(row)

    def event(self, kind: str, **fields: Any) -> None:
        self._queue.put({"event": kind, **fields})

    def close(self, end: dict[str, Any]) -> None:
        """Queue the closing map, wait for the writer to drain, fsync and close."""
        if self._thread is None:
            return
        self._queue.put({"end": end})
        self._queue.put(_STOP)
        self._thread.join()
        self._thread = None

    def _write_loop(self) -> None:
        f, packer = self._file, msgpack.Packer(use_bin_type=True)
        assert f is not None  # open() made it
        get = self._queue.get
        stop = False
        try:
            while not stop:
                time.sleep(BATCH_SECONDS)
                items = [get()]
                try:
                    while len(items) < 4096:
                        items.append(self._queue.get_nowait())
                except queue.Empty:
                    pass
                chunks = []
                for item in items:
                    if item is _STOP:
                        stop = True
                        break
                    chunks.append(packer.pack(item))
                    if not isinstance(item, dict):
                        self.rows_written += 1
                if self.error is None:
                    f.write(b"".join(chunks))
                    f.flush()
            os.fsync(f.fileno())
        except Exception as exc:  # noqa: BLE001 - a disk error, or anything: the loop must know
            text = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
            self.error = f"cannot write the run log {self.path}: {text}"
            while not stop:  # keep draining so the loop never blocks on a dead disk
                stop = get() is _STOP
        finally:
            try:
                f.close()
            except OSError as exc:
                self.error = self.error or f"cannot close the run log {self.path}: {exc}"


@dataclass
class RunLog:
    """A run log read back: header, tick rows as an array (one column per name), events, the
    closing map (None if the run did not end cleanly) and whether the file was cut short."""

    header: dict[str, Any]
    columns: list[str]
    data: np.ndarray
    events: list[dict[str, Any]] = field(default_factory=list)
    end: dict[str, Any] | None = None
    truncated: bool = False

    def column(self, name: str) -> np.ndarray:
        try:
            return self.data[:, self.columns.index(name)]
        except ValueError:
            raise KeyError(f"the log has no column {name!r}") from None


class LogError(Exception):
    """The file is not a readable rtloop run log."""


def read_log(path: str | Path) -> RunLog:
    """Read a run log, up to its last whole record."""
    path = Path(path)
    unpacker = msgpack.Unpacker(raw=False, max_buffer_size=MAX_RECORD_BYTES,
                                strict_map_key=True)
    rows: list[list[float]] = []
    events: list[dict[str, Any]] = []
    header: dict[str, Any] | None = None
    end = None
    truncated = False
    try:
        with open(path, "rb") as f:
            while chunk := f.read(1 << 20):
                unpacker.feed(chunk)
                for obj in unpacker:
                    if header is None:
                        if not (isinstance(obj, dict) and obj.get("format") == FORMAT):
                            raise LogError(f"{path}: not an rtloop run log")
                        header = obj
                    elif isinstance(obj, list):
                        rows.append(obj)
                    elif isinstance(obj, dict) and "end" in obj:
                        end = obj["end"]
                    elif isinstance(obj, dict):
                        events.append(obj)
    except OSError as exc:
        raise LogError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError) as exc:
        if header is None:
            raise LogError(f"{path}: not an rtloop run log ({exc})") from None
        truncated = True
    if header is None:
        raise LogError(f"{path}: empty or not an rtloop run log")
    if unpacker.tell() < path.stat().st_size:
        truncated = True  # a partial last record: kept out
    columns = header.get("columns")
    if not (isinstance(columns, list) and columns and all(isinstance(c, str) for c in columns)):
        raise LogError(f"{path}: the header has no list of column names")
    width = len(columns)
    good = [r for r in rows if len(r) == width]
    try:
        data = np.array(good, dtype=float).reshape(len(good), width)
    except (TypeError, ValueError):  # a row holding something else than numbers: left out
        good = [r for r in good if all(isinstance(v, (int, float)) for v in r)]
        data = np.array(good, dtype=float).reshape(len(good), width)
    return RunLog(header, list(columns), data, events, end, truncated or end is None)


def export_csv(log: RunLog, path: str | Path) -> None:
    """Write the tick rows as CSV, one header row of column names."""
    with open(path, "w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f)
        writer.writerow(log.columns)
        for row in log.data:
            writer.writerow([_fmt(v) for v in row])


def matlab_name(name: str) -> str:
    """``name`` as a MATLAB identifier: letters, digits and ``_``, a letter first, <= 63."""
    ident = "".join(c if c.isascii() and (c.isalnum() or c == "_") else "_" for c in name)
    if not ident[:1].isalpha():
        ident = "x" + ident
    return ident[:63]


def export_mat(log: RunLog, path: str | Path) -> None:
    """Write the run as a MATLAB .mat file (version 5, via scipy.io.savemat).

    Variables: ``t`` (N x 1, s); one struct per joint whose fields are that joint's signals
    (``joint1.position``, ``joint1.voltage_applied``, ``joint1.mu1``, ... each N x 1), so that
    ``load run.mat; plot(t, joint1.position)`` works; any other column as its own variable
    (``seq``); ``data`` (N x C, every column) with ``columns`` (the names, a cell array); and
    ``period``, ``config_file``, ``started``, ``truncated``, ``header_json`` (the whole header).
    Names that are not MATLAB identifiers are made into one (``matlab_name``).
    """
    import json

    from scipy.io import savemat

    variables: dict[str, Any] = {}
    joints: dict[str, dict[str, np.ndarray]] = {}
    for i, name in enumerate(log.columns):
        column = log.data[:, i].reshape(-1, 1)
        joint, dot, signal = name.partition(".")
        if dot:
            joints.setdefault(matlab_name(joint), {})[matlab_name(signal)] = column
        else:
            variables[matlab_name(name)] = column
    variables.update(joints)
    header = log.header
    variables.update(
        data=log.data, columns=np.array(log.columns, dtype=object).reshape(-1, 1),
        period=float(header.get("period", float("nan"))),
        config_file=str(header.get("config_file", "")), started=str(header.get("started", "")),
        truncated=bool(log.truncated), header_json=json.dumps(header, default=str))
    savemat(str(path), variables, long_field_names=True, do_compression=True, oned_as="column")


def _fmt(value: float) -> str:
    return repr(float(value)) if math.isfinite(value) else str(value)
