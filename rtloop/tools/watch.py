"""``rtloop watch``: a live view of a run's telemetry (see :mod:`rtloop.runner.telemetry`).

A ZeroMQ SUB socket connects to the publisher's endpoint; ZeroMQ reconnects by itself, so the
publisher may start later, stop, or restart. Every message is checked (two frames, the topic, a
msgpack map of the documented layout, numbers only) before it is used; a bad one is dropped and
counted. Sizes are bounded: ``MAXMSGSIZE`` on the socket (a larger message closes that
connection, ZeroMQ reconnects) and a bounded receive queue.

What it shows, a few times a second: per joint the reference, position, error, applied voltage
(``SAT`` while the clamp acts) and the adaptive gains; the loop's timing statistics if the run
publishes them; the messages received, missed (from gaps in ``seq``), malformed, and how often
the publisher restarted (``seq`` went back). ``--record FILE`` writes what arrives as an rtloop
run log (``t``, ``seq``, then ``<joint>.<signal>``) that ``rtloop export`` and ``rtloop plot``
read; ``--plot`` opens a live matplotlib window.
"""

from __future__ import annotations

import datetime as _dt
import math
import time
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING, Any

import msgpack
import zmq

from rtloop.runner.telemetry import LAYOUT_VERSION, TOP_KEYS, joints_of
from rtloop.system import endpoints

if TYPE_CHECKING:
    from rtloop.runner.runlog import Recorder

MAX_MESSAGE_BYTES = 1 << 20  # ZMQ_MAXMSGSIZE: no telemetry message comes near it
RCVHWM = 10_000
STALE_AFTER = 1.0  # s without a message: the publisher is shown as silent
RECONNECT_AFTER = 3.0  # s without a message: connect again (see Watcher.poll)


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def decode(frames: list[bytes], topic: bytes) -> dict[str, Any] | None:
    """The message of ``frames`` if it is a valid telemetry message of ``topic``, else None.

    Valid: two frames, the first exactly ``topic``; the second a msgpack map with str keys, a
    number ``t``, an integer ``seq`` >= 0, and per joint a map of numbers.
    """
    if len(frames) != 2 or frames[0] != topic:
        return None
    try:
        msg = msgpack.unpackb(frames[1], raw=False, strict_map_key=True)
    except Exception:  # noqa: BLE001 - any undecodable payload is just malformed
        return None
    if not isinstance(msg, dict) or not _number(msg.get("t")) or not math.isfinite(msg["t"]):
        return None
    seq = msg.get("seq")
    if not isinstance(seq, int) or isinstance(seq, bool) or seq < 0:
        return None
    decimation = msg.get("decimation", 1)
    if not isinstance(decimation, int) or isinstance(decimation, bool) or decimation < 1:
        return None
    for key, value in msg.items():
        if key in TOP_KEYS:
            continue
        if not isinstance(value, dict) or not all(_number(v) for v in value.values()):
            return None
    if "timing" in msg and not isinstance(msg["timing"], dict):
        return None
    for key in ("stamp", "run_start"):
        if key in msg and not (_number(msg[key]) and math.isfinite(msg[key])):
            return None
    return msg


class WatchState:
    """What the subscriber knows: the last message and the counters (constant memory)."""

    def __init__(self) -> None:
        self.received = 0
        self.malformed = 0
        self.dropped = 0  # ticks missed, from gaps in seq
        self.restarts = 0  # seq went back: a new run on the same endpoint
        self.other_topics = 0  # messages of a longer topic with ours as prefix, ignored
        self.last: dict[str, Any] | None = None
        self.last_time: float | None = None  # monotonic time of the last message
        self.timing: dict[str, Any] | None = None

    def feed(self, frames: list[bytes], topic: bytes, now: float) -> dict[str, Any] | None:
        """Account for one received message; returns it if valid. A message of another topic
        that merely starts with ours (SUB filters by prefix: "rtloop2") is ignored."""
        if len(frames) == 2 and frames[0] != topic and frames[0].startswith(topic):
            self.other_topics += 1
            return None
        msg = decode(frames, topic)
        if msg is None:
            self.malformed += 1
            return None
        seq, step = msg["seq"], msg.get("decimation", 1)
        if self.last is not None:
            last = self.last["seq"]
            if seq <= last:
                self.restarts += 1
            elif seq > last + step:
                self.dropped += (seq - last) // step - 1
        self.received += 1
        self.last, self.last_time = msg, now
        if "timing" in msg:
            self.timing = msg["timing"]
        return msg

    def status(self, now: float) -> str:
        if self.last_time is None:
            return "waiting for a publisher"
        quiet = now - self.last_time
        return "live" if quiet < STALE_AFTER else f"silent for {quiet:.0f} s"


def _fmt(v: Any, spec: str = "+9.4f") -> str:
    return format(v, spec) if _number(v) else " " * 8 + "-"


def render(state: WatchState, endpoint: str, topic: str, now: float, rate: float = 0.0) -> str:
    """The text screen of the live view."""
    lines = [f"rtloop watch  {endpoint}  topic {topic!r}  {state.status(now)}"]
    msg = state.last
    if msg is not None:
        lines[0] += f"  t {msg['t']:.3f} s  seq {msg['seq']}"
        if msg.get("layout", LAYOUT_VERSION) != LAYOUT_VERSION:
            lines.append(f"note: message layout {msg.get('layout')}, this watch reads "
                         f"{LAYOUT_VERSION}")
    lines.append(f"received {state.received}  dropped {state.dropped}  malformed "
                 f"{state.malformed}  restarts {state.restarts}  {rate:.0f} msg/s")
    if msg is None:
        return "\n".join(lines)
    lines.append("")
    lines.append(f"{'joint':<10}{'reference':>10}{'position':>10}{'error':>10}{'voltage':>9}")
    for name in joints_of(msg):
        j = msg[name]
        # a joint's command signals are named after its command interface (volts by default)
        command = next((k for k in j if k.endswith("_command")), "voltage_command")
        applied = j.get(command.replace("_command", "_applied"))
        saturated = all(_number(j.get(k)) for k in (command, "disturbance")) \
            and _number(applied) \
            and abs(j[command] + j["disturbance"] - applied) > 1e-9
        lines.append(f"{name:<10}{_fmt(j.get('reference'), '+10.4f')}"
                     f"{_fmt(j.get('position'), '+10.4f')}{_fmt(j.get('error'), '+10.4f')}"
                     f"{_fmt(applied, '+9.2f')}{' SAT' if saturated else ''}")
        gains = [f"{k} {v:.4g}" for k, v in j.items() if k.startswith("mu")]
        extra = [f"{k} {j[k]:+.4f}" for k in ("nu", "aleph", "theta") if k in j]
        if gains or extra:
            lines.append(" " * 10 + "  ".join(extra + gains))
    if state.timing:
        lines.append("")
        lines.append("timing: " + "  ".join(_flat(state.timing)))
    return "\n".join(lines)


def _flat(d: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for k, v in d.items():
        if isinstance(v, dict):
            out += _flat(v, f"{prefix}{k}/")
        elif _number(v):
            out.append(f"{prefix}{k} {v:.4g}")
    return out


class WatchRecorder:
    """Writes the messages received as an rtloop run log (columns from the first message)."""

    def __init__(self, path: str | Path, endpoint: str, topic: str) -> None:
        self.path = Path(path)
        self.endpoint, self.topic = endpoint, topic
        self.recorder: Recorder | None = None
        self.keys: list[tuple[str, str]] = []
        self.skipped = 0  # messages whose layout differs from the first one's

    def _open(self, msg: dict[str, Any]) -> None:
        from rtloop.runner.runlog import FORMAT, VERSION, Recorder

        self.keys = [(j, s) for j in joints_of(msg) for s in msg[j]]
        columns = ["t", "seq"] + [f"{j}.{s}" for j, s in self.keys]
        header = {"format": FORMAT, "version": VERSION, "columns": columns,
                  "source": "rtloop watch", "endpoint": self.endpoint, "topic": self.topic,
                  "started": _dt.datetime.now(_dt.UTC).isoformat(),
                  "joints": joints_of(msg), "layout": msg.get("layout", LAYOUT_VERSION)}
        self.recorder = Recorder(self.path, header)
        self.recorder.open()

    def add(self, msg: dict[str, Any], restarted: bool) -> None:
        if self.recorder is None:
            self._open(msg)
        elif restarted:
            self.recorder.event("publisher_restart", seq=msg["seq"])
        try:
            row = [msg["t"], msg["seq"]] + [msg[j][s] for j, s in self.keys]
        except (KeyError, TypeError):
            self.skipped += 1
            return
        assert self.recorder is not None  # opened above
        self.recorder.record(row)  # the columns are fixed by the first message

    def close(self, state: WatchState) -> None:
        if self.recorder is not None:
            self.recorder.close({"received": state.received, "dropped": state.dropped,
                                 "malformed": state.malformed, "restarts": state.restarts,
                                 "not_recorded": self.skipped})


class Watcher:
    """A SUB socket on ``endpoint`` feeding a :class:`WatchState` (and a recorder, a plot)."""

    def __init__(self, endpoint: str = endpoints.TELEMETRY, topic: str = "rtloop",
                 record: str | Path | None = None, context: zmq.Context | None = None,
                 curve: Any = None) -> None:
        self.endpoint, self.topic = endpoint, topic
        self._topic = topic.encode("utf-8")
        self.state = WatchState()
        self.recorder = WatchRecorder(record, endpoint, topic) if record else None
        self.listeners: list[Any] = []  # objects with add(msg), e.g. the live plot
        self._socket = (context or zmq.Context.instance()).socket(zmq.SUB)
        if curve is not None:  # security.CurveClient: a publisher with [telemetry.curve]
            from rtloop.system.security import secure_client

            secure_client(self._socket, curve)
        self._socket.setsockopt(zmq.MAXMSGSIZE, MAX_MESSAGE_BYTES)
        self._socket.setsockopt(zmq.RCVHWM, RCVHWM)
        self._socket.setsockopt(zmq.LINGER, 0)
        self._socket.setsockopt(zmq.SUBSCRIBE, self._topic)
        self._socket.connect(endpoint)
        self.reconnect_after = RECONNECT_AFTER
        self.reconnects = 0
        self._quiet_since = time.monotonic()
        self._interval = 0.0  # s between the last two batches of messages

    def poll(self, timeout: float) -> int:
        """Wait up to ``timeout`` s for messages, take all that are there; returns how many.

        ZeroMQ reconnects by itself when a publisher goes away, but not after a protocol error
        (a message beyond MAXMSGSIZE ends that connection for good), so after
        ``reconnect_after`` s of silence (or three of the publisher's intervals, if longer,
        up to 30 s: a strongly decimated run) the watcher connects again itself."""
        n = 0
        if not self._socket.poll(int(timeout * 1000), zmq.POLLIN):
            now = time.monotonic()
            if now - self._quiet_since > max(self.reconnect_after, min(3 * self._interval, 30)):
                try:
                    self._socket.disconnect(self.endpoint)
                except zmq.ZMQError:
                    pass  # the connection is already gone
                self._socket.connect(self.endpoint)
                self.reconnects += 1
                self._quiet_since = now
            return 0
        now = time.monotonic()
        if self.state.last_time is not None:
            self._interval = now - self.state.last_time
        self._quiet_since = now
        state = self.state
        while True:
            try:
                frames = self._socket.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return n
            n += 1
            restarts = state.restarts
            msg = state.feed(frames, self._topic, time.monotonic())
            if msg is None:
                continue
            if self.recorder is not None:
                self.recorder.add(msg, state.restarts != restarts)
            for listener in self.listeners:
                listener.add(msg)
            if n >= RCVHWM:
                return n

    def close(self) -> None:
        if self.recorder is not None:
            self.recorder.close(self.state)
        self._socket.close(0)


class LivePlot:
    """A matplotlib window of the last ``window`` seconds: per joint, the reference, desired
    and measured position, and the applied voltage."""

    def __init__(self, window: float = 10.0, points: int = 4000) -> None:
        import matplotlib.pyplot as plt

        self.plt = plt
        self.window = window
        self.points = points
        self.figure: Any = None  # a matplotlib Figure, once built
        self.series: dict[str, dict[str, deque]] = {}
        self.lines: dict[tuple[str, str], Any] = {}
        self.axes: dict[str, Any] = {}

    def add(self, msg: dict[str, Any]) -> None:
        if self.series and msg["t"] < max(s["t"][-1] for s in self.series.values()):
            for s in self.series.values():  # a new run: start the window afresh
                for d in s.values():
                    d.clear()
        for joint in joints_of(msg):
            s = self.series.setdefault(joint, {k: deque(maxlen=self.points) for k in (
                "t", "reference", "desired", "position", "voltage_applied")})
            s["t"].append(msg["t"])
            for k in ("reference", "desired", "position", "voltage_applied"):
                s[k].append(msg[joint].get(k, math.nan))

    def _build(self) -> None:
        joints = list(self.series)
        self.figure, axes = self.plt.subplots(2, len(joints), squeeze=False, sharex="col",
                                              figsize=(6 * len(joints), 6))
        for i, joint in enumerate(joints):
            top, bottom = axes[0][i], axes[1][i]
            top.set_title(f"{joint}: position (rad)")
            bottom.set_title(f"{joint}: applied voltage (V)")
            bottom.set_xlabel("t (s)")
            for k, style in (("reference", ":"), ("desired", "--"), ("position", "-")):
                (self.lines[joint, k],) = top.plot([], [], style, label=k)
            (self.lines[joint, "voltage_applied"],) = bottom.plot([], [], "-")
            top.legend(loc="upper left")
            self.axes[joint] = (top, bottom)

    def draw(self) -> bool:
        """Redraw; returns False once the window has been closed."""
        if not self.series:
            return True
        if self.figure is None:
            self._build()
        elif not self.plt.fignum_exists(self.figure.number):
            return False
        for joint, s in self.series.items():
            if joint not in self.axes:
                continue
            t = list(s["t"])
            for k in ("reference", "desired", "position", "voltage_applied"):
                self.lines[joint, k].set_data(t, list(s[k]))
            for ax in self.axes[joint]:
                ax.relim()
                ax.autoscale_view()
                if t:
                    ax.set_xlim(max(t[0], t[-1] - self.window), max(t[-1], t[0] + 1e-3))
        self.figure.canvas.draw_idle()
        return True


def interactive_backend() -> bool:
    """Whether matplotlib can open a window here (not a file-only backend such as Agg)."""
    import matplotlib

    return matplotlib.get_backend().lower() not in (
        "agg", "pdf", "ps", "svg", "cairo", "template", "pgf")


def watch(endpoint: str, topic: str, record: str | None = None, plot: bool = False,
          count: int | None = None, refresh: float = 0.25, stream: Any = None,
          curve: Any = None, foxglove: str | None = None) -> WatchState:
    """The ``rtloop watch`` loop: until Ctrl-C, ``count`` messages, or the window closes.
    ``foxglove`` (``ws://HOST:PORT``) also serves every message to Foxglove
    (:mod:`rtloop.tools.foxglove`)."""
    import sys

    stream = stream or sys.stdout
    tty = stream.isatty()
    bridge = None
    notes: list[str] = []  # kept on a terminal's screen (stderr's lines are drawn over)
    if foxglove:
        from rtloop.tools.foxglove import SUBPROTOCOLS, FoxgloveBridge, loopback_warning

        bridge = FoxgloveBridge(foxglove)  # first: a busy port fails before anything else
        warning = loopback_warning(foxglove)
        if warning:
            print(f"rtloop watch: warning: {warning}", file=sys.stderr)
            notes.append(f"warning: {warning}")
        stream.write(f"foxglove: {bridge.url} (in Foxglove: Open connection, Foxglove "
                     f"WebSocket, this URL; subprotocol {SUBPROTOCOLS[0]})\n")
        stream.flush()
    watcher = Watcher(endpoint, topic, record, curve=curve)
    if bridge is not None:
        watcher.listeners.append(bridge)
    live = None
    if plot:
        live = LivePlot()
        watcher.listeners.append(live)
    last_shown, last_received = time.monotonic(), 0

    def show(now: float, rate: float) -> None:
        screen = render(watcher.state, endpoint, topic, now, rate)
        if tty and bridge is not None:
            refused = [f"foxglove: {bridge.log.refused} client(s) refused; the last: "
                       f"{bridge.log.last}"] if bridge.log.refused else []
            screen = "\n".join([screen, *notes, *refused])
        # a terminal is redrawn in place; a pipe gets one status line a refresh
        stream.write("\x1b[H\x1b[J" + screen + "\n" if tty else screen.splitlines()[1] + "\n")
        stream.flush()

    show(last_shown, 0.0)
    try:
        while count is None or watcher.state.received < count:
            watcher.poll(refresh if live is None else 0.0)
            now = time.monotonic()
            if live is not None:
                if not live.draw():
                    break
                live.plt.pause(refresh)
            if now - last_shown >= refresh:
                rate = (watcher.state.received - last_received) / (now - last_shown)
                last_shown, last_received = now, watcher.state.received
                show(now, rate)
    except KeyboardInterrupt:
        pass
    finally:
        watcher.close()
        if bridge is not None:
            bridge.close()
    if tty:
        show(time.monotonic(), 0.0)  # the last state stays on the screen
    state = watcher.state
    stream.write(f"rtloop watch: received {state.received}, dropped {state.dropped}, "
                 f"malformed {state.malformed}, restarts {state.restarts}"
                 + (f"; recorded to {record}" if record else "") + "\n")
    return state
