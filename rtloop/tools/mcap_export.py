"""``rtloop export LOG --mcap FILE``: a run log as an MCAP file for Foxglove and PlotJuggler.

MCAP (https://mcap.dev) is the log container both tools open directly. The file holds, with
JSON message encoding and a JSON Schema per channel (``jsonschema``, which both read):

- one channel per joint, topic ``/<joint>``, one message per tick: ``{"t": ..., "<signal>":
  ...}`` with every ``<joint>.<signal>`` column of the log (reference, desired, position,
  velocity, error, voltages, the controller's signals);
- ``/columns`` for any other column of the log (``seq`` in a log of ``rtloop watch
  --record``), if there is one;
- ``/events``: the log's events (faults, run-time changes, the end), at their tick's time;
- a metadata record ``rtloop`` with the header's config file, start, clock and period.

Every message's log time (and publish time) is the tick's time ``t`` in nanoseconds from the
start of the run, exactly (``round(t * 1e9)``), so the file of a lockstep run is the same for the
same seed. A value that is not finite (NaN, inf: JSON has no such number) is written as
``null``. Needs the optional extra ``foxglove`` (the ``mcap`` package).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from rtloop.runner.runlog import RunLog

EVENTS_TOPIC = "/events"
OTHER_TOPIC = "/columns"


def _schema(name: str, fields: list[str]) -> bytes:
    properties: dict[str, Any] = {"t": {"type": "number", "description": "s, the tick's time"}}
    properties.update({f: {"type": ["number", "null"]} for f in fields})
    return json.dumps({"title": name, "type": "object", "properties": properties}).encode()


def _number(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def nanoseconds(t: float) -> int:
    """A tick's time ``t`` (s) as an MCAP log time (ns)."""
    return max(0, round(t * 1e9))


def channel_layout(columns: list[str]) -> dict[str, list[tuple[str, int]]]:
    """Topic -> [(field, column index)] for the log's columns after ``t``."""
    layout: dict[str, list[tuple[str, int]]] = {}
    for i, name in enumerate(columns):
        if i == 0:
            continue
        joint, dot, signal = name.partition(".")
        topic, field = (f"/{joint}", signal) if dot else (OTHER_TOPIC, name)
        layout.setdefault(topic, []).append((field, i))
    return layout


def export_mcap(log: RunLog, path: str | Path) -> dict[str, int]:
    """Write ``log`` as an MCAP file (see the module docstring); returns messages per topic."""
    try:
        from mcap.writer import Writer
    except ImportError:
        raise ImportError("rtloop export --mcap needs the optional extra: "
                          "pip install -e '.[foxglove]'") from None
    import rtloop

    if not log.columns or log.columns[0] != "t":
        raise ValueError("the log's first column is not 't'")
    layout = channel_layout(log.columns)
    period = float(log.header.get("period") or 0.0)
    counts: dict[str, int] = {}
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start(profile="", library=f"rtloop {rtloop.__version__}")
        channels = {}
        for topic, fields in layout.items():
            schema = writer.register_schema(f"rtloop{topic.replace('/', '.')}", "jsonschema",
                                            _schema(topic, [name for name, _ in fields]))
            channels[topic] = writer.register_channel(topic, "json", schema)
            counts[topic] = 0
        events_schema = writer.register_schema(
            "rtloop.events", "jsonschema",
            json.dumps({"title": "rtloop event", "type": "object",
                        "properties": {"event": {"type": "string"},
                                       "tick": {"type": "integer"}}}).encode())
        events = writer.register_channel(EVENTS_TOPIC, "json", events_schema)
        counts[EVENTS_TOPIC] = 0
        for k, row in enumerate(log.data):
            t = float(row[0])
            stamp = nanoseconds(t)
            for topic, fields in layout.items():
                message: dict[str, float | None] = {"t": t}
                message.update({name: _number(row[i]) for name, i in fields})
                writer.add_message(channels[topic], stamp, json.dumps(message).encode(), stamp,
                                   sequence=k)
                counts[topic] += 1
        last = float(log.data[-1, 0]) if len(log.data) else 0.0
        for n, event in enumerate(log.events + ([{"event": "end", **log.end}] if log.end else [])):
            tick = event.get("tick")
            t = tick * period if isinstance(tick, int) and period > 0 else last
            writer.add_message(events, nanoseconds(t), json.dumps(event, default=str).encode(),
                               nanoseconds(t), sequence=n)
            counts[EVENTS_TOPIC] += 1
        header = log.header
        writer.add_metadata("rtloop", {
            "config_file": str(header.get("config_file", "")),
            "started": str(header.get("started", "")), "clock": str(header.get("clock", "")),
            "period": str(header.get("period", "")), "truncated": str(bool(log.truncated))})
        writer.finish()
    return counts
