"""The run log: every tick of a run, append-only, each record framed and checksummed.

Format (version 2). The file is a sequence of framed records::

    SYNC (4 bytes: C1 52 54 C1) | length u32 | seq u32 | rows_before u32 | crc32 u32 | payload

little-endian; ``payload`` is ``length`` bytes of msgpack (no pickle: maps, arrays, str and
numbers); ``seq`` counts the records from 0; ``rows_before`` is how many tick rows the log holds
before this record; ``crc32`` (zlib) covers ``length``, ``seq``, ``rows_before`` and the payload.
0xC1 is the one byte msgpack never uses, so the marker is rare inside payloads, and a false one
fails its checksum. The records are, in order:

1. the header map (:func:`run_header`), twice (a damaged bit in the one that names the columns
   costs nothing): ``{"format": "rtloop-log", "version": 2, "columns": [...], "units": {...},
   "config": {...}, "settings": {...}, ...}`` (``units`` the unit of each column it knows,
   ``"<joint>.voltage_applied": "V"``, ``"<joint>.torque_applied": "N m"``: a joint's command
   columns are named after its command interface; ``config`` the raw table, after overrides;
   ``settings`` what the run validated and used, every default filled in);
2. one array per tick, the values in ``columns`` order (``t`` first);
3. event maps ``{"event": "fault", "tick": k, "message": ...}`` where something happened;
4. a closing map ``{"end": {...}, "rows": N}``: the run's summary and the number of tick rows
   written, so a log that lost rows at its end is told from a complete one.

The reader (:func:`read_log`) checks every record; after a damaged one (a bad marker, length or
checksum) it finds the next good record by its marker, and it says what it could not read:
:attr:`RunLog.damage` lists every damaged or missing stretch with the rows lost there and the
ticks and times around it (the counters of the frames make the count exact). A log cut short (a
crash, ``kill -9``) reads back up to its last whole record, and says so. Version 1 logs (bare
msgpack objects, no frames) are still read.

Writing: :class:`LogWriter` frames and writes records synchronously (one writer, no thread);
:class:`Recorder` puts it behind a queue and a thread so the loop's ``record`` never blocks.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime as _dt
import math
import mmap
import os
import platform
import queue
import struct
import threading
import time
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

import msgpack
import numpy as np

if TYPE_CHECKING:
    from rtloop.config.schema import Config

FORMAT = "rtloop-log"
VERSION = 2
MAX_RECORD_BYTES = 64 * 1024 * 1024  # no header or row is larger; bounds the reader's buffer
SYNC = b"\xc1RT\xc1"
_FRAME = struct.Struct("<4sIIII")  # sync, length, seq, rows_before, crc32
_COUNTERS = struct.Struct("<III")  # what the checksum covers besides the payload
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
                                    "plausibility_window": j.plausibility_window,
                                    "actuator": plain(j.actuator)}
                           for j in config.joints}}
    if config.controller_kind is not None:  # a law across every joint
        settings["controller_kind"] = config.controller_kind
        settings["controller"] = plain(config.controller)
    return {
        "format": FORMAT, "version": VERSION, "columns": columns, "units": column_units(config),
        "config_file": config.file, "config": config.raw, "settings": settings,
        "started": _dt.datetime.now(_dt.UTC).isoformat(),
        "period": config.run.period, "clock": config.run.clock, "seed": config.run.seed,
        "joints": [j.name for j in config.joints],
        "versions": {"rtloop": rtloop.__version__, "python": platform.python_version(),
                     "numpy": np.__version__, "scipy": scipy.__version__,
                     "msgpack": ".".join(map(str, msgpack.version))},
    }


def column_units(config: Config) -> dict[str, str]:
    """The unit of each command column (``<joint>.voltage_command``: "V", ``<joint>.
    torque_applied``: "N m", and ``<joint>.disturbance``, in the command's unit) and of the
    measurements, for readers that plot or convert them."""
    from rtloop.settings.interfaces import units

    out = {"t": "s"}
    for j in config.joints:
        out.update({f"{j.name}.{c}": "rad" for c in ("reference", "desired", "position",
                                                     "error")})
        out[f"{j.name}.velocity"] = "rad/s"
        out.update({f"{j.name}.{c}": u for c, u in units(j.actuator.command).items()})
    return out


_STOP = object()


def frame(payload: bytes, seq: int, rows_before: int) -> bytes:
    """One record of the format: marker, counters, checksum, payload."""
    counters = _COUNTERS.pack(len(payload), seq, rows_before)
    crc = zlib.crc32(payload, zlib.crc32(counters))
    return SYNC + counters + struct.pack("<I", crc) + payload


class LogWriter:
    """Frames records onto an open binary file, synchronously (no thread, no queue).

    ``rows`` and ``records`` count what was framed. The header goes out twice.
    """

    def __init__(self, file: BinaryIO, header: dict[str, Any] | None, *, records: int = 0,
                 rows: int = 0) -> None:
        """``header`` None: continue a log whose whole records (``records`` of them, ``rows``
        rows) end where ``file`` is (:func:`log_tail`)."""
        self.file = file
        self.rows = rows
        self.records = records
        self._packer = msgpack.Packer(use_bin_type=True)
        if header is not None:
            self.file.write(self.pack(header) + self.pack(header))

    def pack(self, item: Sequence[float] | dict[str, Any]) -> bytes:
        """The framed record of a row (a sequence) or a map; counts it."""
        data = frame(self._packer.pack(item), self.records, self.rows)
        self.records += 1
        if not isinstance(item, dict):
            self.rows += 1
        return data

    def end(self, summary: dict[str, Any]) -> bytes:
        """The framed closing map: the summary and the number of rows written."""
        return self.pack({"end": summary, "rows": self.rows})


class Recorder:
    """Writes the run log from a queue fed by the loop (one writer thread, started by open)."""

    def __init__(self, path: str | Path, header: dict[str, Any]) -> None:
        self.path = Path(path)
        self.header = header
        self.rows_written = 0
        self.marked = 0  # the value of the last marker whose records are written (mark())
        self.error: str | None = None
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._file: BinaryIO | None = None
        self._writer: LogWriter | None = None

    def open(self) -> None:
        """Create the file and write the header synchronously: a run whose log cannot be
        written does not start (raises OSError)."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "xb")  # noqa: SIM115 - closed by the writer thread
        try:
            self._writer = LogWriter(self._file, self.header)
            self._file.flush()
        except BaseException:
            self._file.close()
            raise
        self._thread = threading.Thread(target=self._write_loop, name="rtloop-recorder",
                                        daemon=True)
        self._thread.start()

    def record(self, row: Sequence[float]) -> None:
        """Queue one tick's row; never blocks."""
        self._queue.put(row)

    def event(self, kind: str, **fields: Any) -> None:
        self._queue.put({"event": kind, **fields})

    def mark(self, value: int) -> None:
        """Queue a marker: once everything queued before it is written (and flushed),
        ``marked`` is ``value``."""
        self._queue.put(_Mark(value))

    def close(self, end: dict[str, Any]) -> None:
        """Queue the closing map, wait for the writer to drain, fsync and close."""
        if self._thread is None:
            return
        self._queue.put(_End(end))
        self._queue.put(_STOP)
        self._thread.join()
        self._thread = None

    def _write_loop(self) -> None:
        f, writer = self._file, self._writer
        assert f is not None and writer is not None  # open() made them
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
                marked = None
                for item in items:
                    if item is _STOP:
                        stop = True
                        break
                    if isinstance(item, _Mark):
                        marked = item.value
                    elif isinstance(item, _End):
                        chunks.append(writer.end(item.summary))
                    else:
                        chunks.append(writer.pack(item))
                self.rows_written = writer.rows
                if self.error is None:
                    f.write(b"".join(chunks))
                    f.flush()
                    if marked is not None:
                        self.marked = marked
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


@dataclass(frozen=True)
class _End:
    summary: dict[str, Any]


@dataclass(frozen=True)
class _Mark:
    value: int


# ---------------------------------------------------------------------------- reading


@dataclass(frozen=True)
class Damage:
    """A stretch of the log that could not be read, or that is missing.

    ``kind``: ``"damaged"`` (bytes that are not good records: a flipped bit, garbage),
    ``"cut"`` (the file ends inside a record, or without its closing map), ``"missing"`` (the
    counters of the records on each side, or the closing map, say rows are not there).
    ``offset``/``size``: where in the file (bytes). ``rows_lost``: tick rows lost there (None
    where no later record tells). ``records_lost``: records of any kind (rows, events) lost.
    ``after``/``before``: the (tick, t) of the last good row before and the first after, or None.
    """

    kind: str
    offset: int
    size: int
    rows_lost: int | None
    records_lost: int | None
    after: tuple[int, float] | None
    before: tuple[int, float] | None
    note: str = ""

    def describe(self) -> str:
        where = _where(self.after, self.before)
        first = self.after[0] + 1 if self.after else 0  # the ticks lost, where the rows
        if self.before and self.rows_lost and self.before[0] - first == self.rows_lost:
            last = self.before[0] - 1  # on each side leave no doubt
            ticks = f"tick {first}" if first == last else f"ticks {first}..{last}"
            where = f"({ticks}, {where})"
        lost = ("an unknown number of rows" if self.rows_lost is None
                else f"{self.rows_lost} row{'s' if self.rows_lost != 1 else ''}")
        others = ""
        if self.records_lost is not None and self.rows_lost is not None \
                and self.records_lost > self.rows_lost:
            n = self.records_lost - self.rows_lost
            others = f" and {n} event{'s' if n != 1 else ''}"
        span = f"bytes {self.offset}..{self.offset + self.size}" if self.size else \
            f"at byte {self.offset}"
        if self.note:
            return f"{self.kind}: {span}, {self.note}"
        if self.kind == "damaged":
            return f"damaged: {span}, {lost}{others} lost {where}"
        if self.kind == "cut" and not self.size:
            return f"cut short: no closing record (the run did not end cleanly), {lost} lost " \
                   f"{where}"
        if self.kind == "cut":
            return f"cut short: {span} are a partial record, {lost} lost {where}"
        return f"missing: {lost}{others} {where}"


def _where(after: tuple[int, float] | None, before: tuple[int, float] | None) -> str:
    def tick(p: tuple[int, float]) -> str:
        return f"tick {p[0]} (t = {p[1]:.6g} s)"

    if after and before:
        return f"between {tick(after)} and {tick(before)}"
    if after:
        return f"after {tick(after)}"
    if before:
        return f"before {tick(before)}"
    return "(no tick row on either side)"


@dataclass
class RunLog:
    """A run log read back: header, tick rows as an array (one column per name), events, the
    closing map (None if the run did not end cleanly), whether the file was cut short, and
    every stretch that could not be read (:attr:`damage`; empty for an intact log)."""

    header: dict[str, Any]
    columns: list[str]
    data: np.ndarray
    events: list[dict[str, Any]] = field(default_factory=list)
    end: dict[str, Any] | None = None
    truncated: bool = False
    damage: list[Damage] = field(default_factory=list)

    def column(self, name: str) -> np.ndarray:
        try:
            return self.data[:, self.columns.index(name)]
        except ValueError:
            raise KeyError(f"the log has no column {name!r}") from None

    @property
    def intact(self) -> bool:
        """Every record read back, the closing map there and its row count met."""
        return not self.damage and not self.truncated

    @property
    def rows_lost(self) -> int:
        """Rows known lost (a stretch of unknown size counts as none here: see damage)."""
        return sum(d.rows_lost or 0 for d in self.damage)

    def problems(self) -> list[str]:
        """One line per damaged or missing stretch."""
        return [d.describe() for d in self.damage]

    def unfinished(self) -> str | None:
        """Why the run of this log did not end by itself (its loop process killed or lost, the
        log cut short), with its last tick; None for a run that ended by itself (completed,
        stopped or faulted: the loop safe-stopped and wrote the closing record)."""
        if self.end is not None and self.end.get("exit_reason") != "loop_lost":
            return None
        last = "no tick logged"
        if len(self.data):
            t = float(self.data[-1, 0])
            period = self.header.get("period")
            last = f"its last tick {round(t / period)} (t = {t:.6g} s)" \
                if isinstance(period, (int, float)) and period > 0 else f"its last t = {t:.6g} s"
        if self.end is None:
            return f"it ends without its closing record (the run and its companion killed or " \
                   f"crashed); {last}"
        why = self.end.get("message") or "it ended without its end record"
        return f"its loop process was killed or lost ({why}): no safe stop is recorded; {last}"


class LogError(Exception):
    """The file is not a readable rtloop run log."""


def read_log(path: str | Path) -> RunLog:
    """Read a run log: every good record, with a report of the stretches it could not read."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size == 0:
                raise LogError(f"{path}: empty or not an rtloop run log")
            with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
                if buf.find(SYNC, 0, 1 << 20) < 0:  # no frame in the first MB: version 1
                    return _read_v1(path, buf)
                return _read_framed(path, buf)
    except OSError as exc:
        raise LogError(f"{path}: cannot read: {exc.strerror or exc}") from None


def _unpack(payload: bytes) -> Any:
    return msgpack.unpackb(payload, raw=False, strict_map_key=True)


def _records(buf: mmap.mmap, pos: int = 0):
    """(offset, seq, rows_before, object) of each good record from ``pos`` on, and (offset,
    None, None, size) of each stretch between them that is not one."""
    size = len(buf)
    bad_from: int | None = None
    header_size = _FRAME.size
    while pos < size:
        good = False
        if pos + header_size <= size:
            sync, length, seq, rows_before, crc = _FRAME.unpack_from(buf, pos)
            end = pos + header_size + length
            if sync == SYNC and length <= MAX_RECORD_BYTES and end <= size:
                payload = buf[pos + header_size:end]
                counters = buf[pos + 4:pos + 16]
                if zlib.crc32(payload, zlib.crc32(counters)) == crc:
                    try:
                        obj = _unpack(payload)
                        good = True
                    except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError,
                            msgpack.StackError):
                        pass  # a good checksum over a bad payload: a writer's bug, still damage
        if good:
            if bad_from is not None:
                yield bad_from, None, None, (pos - bad_from)
                bad_from = None
            yield pos, seq, rows_before, obj
            pos = end
            continue
        if bad_from is None:
            bad_from = pos
        found = buf.find(SYNC, pos + 1)
        pos = size if found < 0 else found
    if bad_from is not None:
        yield bad_from, None, None, (size - bad_from)


def _read_framed(path: Path, buf: mmap.mmap) -> RunLog:
    header: dict[str, Any] | None = None
    period = 0.0
    rows: list[list[float]] = []
    events: list[dict[str, Any]] = []
    end: dict[str, Any] | None = None
    end_rows: int | None = None
    damage: list[Damage] = []
    # The last good record: its seq, the rows counted up to and including it, the last row.
    last_seq, last_rows = -1, 0
    last_row: tuple[int, float] | None = None
    pending: tuple[int, int] | None = None  # a damaged stretch waiting for the next good record
    after_end = False

    def tick_of(row: list) -> tuple[int, float] | None:
        t = row[0] if row and isinstance(row[0], (int, float)) else None
        if t is None or not math.isfinite(t):
            return None
        return (round(t / period) if period > 0 else -1, float(t))

    for offset, seq, rows_before, obj in _records(buf):
        if seq is None:  # a stretch that is not a good record
            pending = (offset, obj)
            continue
        if isinstance(obj, dict) and obj.get("format") == FORMAT and seq <= 1:
            if header is None:
                header = obj
                period = float(obj.get("period") or 0.0) if isinstance(
                    obj.get("period"), (int, float)) else 0.0
            if pending is not None or seq != last_seq + 1:
                off, sz = pending if pending is not None else (offset, 0)
                damage.append(Damage("damaged", off, sz, 0, 1, None, None,
                                     "one of the two copies of the header (the other was read)"))
                pending = None
            last_seq = seq
            continue
        if header is None:
            raise LogError(f"{path}: its header is damaged or missing: not readable")
        row_now = tick_of(obj) if isinstance(obj, list) else None
        lost_records = seq - last_seq - 1
        lost_rows = rows_before - last_rows
        if pending is not None or lost_records > 0 or lost_rows != 0:
            off, sz = pending if pending is not None else (offset, 0)
            kind = "damaged" if pending is not None else "missing"
            note = ""
            if last_seq == 0:  # the second copy of the header is among the records lost
                lost_records -= 1
                note = "" if lost_records or lost_rows else \
                    "one of the two copies of the header (the other was read)"
            damage.append(Damage(kind, off, sz, max(lost_rows, 0), max(lost_records, 0),
                                 last_row, row_now, note))
            pending = None
        last_seq, last_rows = seq, rows_before
        if isinstance(obj, list):
            rows.append(obj)
            last_rows += 1
            if row_now is not None:
                last_row = row_now
        elif isinstance(obj, dict) and "end" in obj:
            end = obj["end"] if isinstance(obj["end"], dict) else {}
            end_rows = obj.get("rows") if isinstance(obj.get("rows"), int) else None
            after_end = True
        elif isinstance(obj, dict):
            events.append(obj)
    if header is None:
        raise LogError(f"{path}: not an rtloop run log (no readable header)")
    truncated = end is None
    if pending is not None:  # bytes after the last good record: a partial record, or garbage
        kind = "cut" if not after_end and _partial(buf, pending[0]) else "damaged"
        damage.append(Damage(kind, pending[0], pending[1], None, None, last_row, None))
        truncated = True
    elif end is None:
        damage.append(Damage("cut", len(buf), 0, None, None, last_row, None))
    if end_rows is not None and end_rows != last_rows:
        damage.append(Damage("missing", len(buf), 0, end_rows - last_rows, None, last_row, None))
    return _assemble(path, header, rows, events, end, truncated, damage)


@dataclass
class LogTail:
    """Where another writer left a log: its whole records end at ``offset`` (a partial record
    after it is to be cut off), ``records`` and ``rows`` of them; the time of its last row
    (None: none), and the event maps after that row. ``closed``: it ends with its closing map
    (a companion's loss note does not count: ``offset`` is before it)."""

    offset: int
    records: int
    rows: int
    last_t: float | None
    events: list[dict[str, Any]]
    closed: bool


TAIL_WINDOW = 1 << 20  # bytes read back from the end of a log to find its last row


def log_tail(path: str | Path) -> LogTail:
    """:class:`LogTail` of the log at ``path``, from its last bytes (a larger stretch only if
    they hold no row). Raises LogError for a file with no whole record."""
    path = Path(path)
    try:
        with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            window = TAIL_WINDOW
            while True:
                start = max(0, len(buf) - window)
                tail = _tail_from(buf, buf.find(SYNC, start) if start else 0)
                if tail is not None and (tail.last_t is not None or start == 0):
                    return tail
                if start == 0:
                    raise LogError(f"{path}: no whole record to continue from")
                window *= 8
    except (OSError, ValueError) as exc:  # ValueError: mmap of an empty file
        raise LogError(f"{path}: cannot read: {getattr(exc, 'strerror', None) or exc}") from None


def _tail_from(buf: mmap.mmap, pos: int) -> LogTail | None:
    if pos < 0:
        return None
    tail: LogTail | None = None
    before_loss: tuple[int, int, int] | None = None  # a loss note: where it starts, its counters
    for offset, seq, rows_before, obj in _records(buf, pos):
        if seq is None:
            continue  # damage inside the file, or the torn tail: cut off after the last good
        end = offset + _FRAME.size + _FRAME.unpack_from(buf, offset)[1]
        if tail is None:
            tail = LogTail(end, seq + 1, rows_before, None, [], False)
        tail.offset, tail.records, tail.rows, tail.closed = end, seq + 1, rows_before, False
        if isinstance(obj, list):
            tail.rows += 1
            tail.events = []
            if obj and isinstance(obj[0], (int, float)):
                tail.last_t = float(obj[0])
            before_loss = None
        elif isinstance(obj, dict) and "end" in obj:
            end_map = obj["end"] if isinstance(obj["end"], dict) else {}
            if end_map.get("exit_reason") == "loop_lost":  # continue before the loss note
                tail.offset, tail.records, tail.rows = before_loss or (offset, seq, rows_before)
                if before_loss is not None:
                    tail.events = tail.events[:-1]
            else:
                tail.closed = True
            before_loss = None
        elif isinstance(obj, dict) and obj.get("format") != FORMAT:
            tail.events.append(obj)
            before_loss = (offset, seq, rows_before) if obj.get("event") == "loop_lost" else None
    return tail


def _partial(buf: mmap.mmap, offset: int) -> bool:
    """Does a record start at ``offset`` that the end of the file cuts short?"""
    if len(buf) - offset < _FRAME.size:
        return buf[offset:offset + 4] == SYNC[:len(buf) - offset][:4]
    sync, length = _FRAME.unpack_from(buf, offset)[:2]
    return sync == SYNC and offset + _FRAME.size + length > len(buf)


def _assemble(path: Path, header: dict[str, Any], rows: list, events: list,
              end: dict[str, Any] | None, truncated: bool, damage: list[Damage]) -> RunLog:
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
    return RunLog(header, list(columns), data, events, end, truncated or end is None, damage)


def _read_v1(path: Path, buf: mmap.mmap) -> RunLog:
    """Version 1: bare msgpack objects, no checksums; read up to the last whole record."""
    unpacker = msgpack.Unpacker(raw=False, max_buffer_size=MAX_RECORD_BYTES,
                                strict_map_key=True)
    rows: list[list[float]] = []
    events: list[dict[str, Any]] = []
    header: dict[str, Any] | None = None
    end = None
    truncated = False
    try:
        for start in range(0, len(buf), 1 << 20):
            unpacker.feed(buf[start:start + (1 << 20)])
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
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError) as exc:
        if header is None:
            raise LogError(f"{path}: not an rtloop run log ({exc})") from None
        truncated = True
    if header is None:
        raise LogError(f"{path}: empty or not an rtloop run log")
    if unpacker.tell() < len(buf):
        truncated = True  # a partial last record: kept out
    damage = []
    if truncated:  # version 1 cannot tell where or how much: say only that
        damage.append(Damage("cut", unpacker.tell(), len(buf) - unpacker.tell(), None, None,
                             None, None))
    return _assemble(path, header, rows, events, end, truncated, damage)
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
    (``seq``); ``data`` (N x C, every column) with ``column_names`` (the names, a cell array;
    not ``columns``, an Octave built-in); and ``period``, ``config_file``, ``started``,
    ``truncated``, ``header_json`` (the whole header). Names that are not MATLAB identifiers are
    made into one (``matlab_name``); a joint whose name would overwrite one of those variables
    or shadow a built-in (a log older than the check of :mod:`rtloop.settings.names`) is
    ``joint_<name>``.
    """
    import json

    from scipy.io import savemat

    from rtloop.settings.names import joint_name_problem

    variables: dict[str, Any] = {}
    joints: dict[str, dict[str, np.ndarray]] = {}
    for i, name in enumerate(log.columns):
        column = log.data[:, i].reshape(-1, 1)
        joint, dot, signal = name.partition(".")
        if dot:
            struct = matlab_name(joint)
            if joint_name_problem(struct):
                struct = matlab_name(f"joint_{struct}")
            joints.setdefault(struct, {})[matlab_name(signal)] = column
        else:
            variables[matlab_name(name)] = column
    variables.update(joints)
    header = log.header
    variables.update(
        data=log.data, column_names=np.array(log.columns, dtype=object).reshape(-1, 1),
        period=float(header.get("period", float("nan"))),
        config_file=str(header.get("config_file", "")), started=str(header.get("started", "")),
        truncated=bool(log.truncated), header_json=json.dumps(header, default=str))
    savemat(str(path), variables, long_field_names=True, do_compression=True, oned_as="column")


def _fmt(value: float) -> str:
    return repr(float(value)) if math.isfinite(value) else str(value)
