"""The progress line of ``rtloop run`` on a terminal: simulated time, error, voltage, overruns.

A sink whose ``record(row)`` only keeps a reference to the latest row; a thread of its own
formats and prints it a few times a second. In ``rtloop run`` it runs in the run's companion
process (:mod:`rtloop.runner.companion`), on a copy of the terminal's file descriptor, so the loop's
process never writes to the terminal during the run. ``rtloop run`` uses it only when stdout is a
terminal: a pipe or a file gets the summary alone.
"""

from __future__ import annotations

import shutil
import threading
from collections.abc import Sequence
from typing import Any, TextIO

from rtloop.settings.interfaces import INTERFACES


class Progress:
    """Prints ``\\r``-refreshed lines of the last row to ``stream`` every ``interval`` s."""

    def __init__(self, columns: Sequence[str], stream: TextIO, duration: float,
                 timing: Any = None, interval: float = 0.25) -> None:
        self.stream = stream
        self.duration = duration
        self.interval = interval
        self._live = getattr(timing, "live", None)
        index = {name: i for i, name in enumerate(columns)}
        # (name, error, command, disturbance, applied, how the command shows): column indices
        self._joints: list[tuple[str, int, int, int, int, str]] = []
        for name in dict.fromkeys(c.partition(".")[0] for c in columns[1:]):
            for interface in INTERFACES.values():  # its columns name its command interface
                try:
                    e, c, d, a = (index[f"{name}.{s}"] for s in (
                        "error", interface.command_column, "disturbance",
                        interface.applied_column))
                except KeyError:
                    continue
                label = "V" if interface.unit == "V" else interface.name
                self._joints.append((name, e, c, d, a, f"{label} {{:+6.2f}} {interface.unit}"))
                break
        self._row: Sequence[float] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def record(self, row: Sequence[float]) -> None:
        """Keep the latest row (one assignment: never blocks)."""
        self._row = row

    def line(self, row: Sequence[float]) -> str:
        """One progress line for ``row``."""
        parts = [f"t {row[0]:8.3f} / {self.duration:.3f} s"]
        for name, error, command, disturbance, applied, shown in self._joints:
            saturated = abs(row[command] + row[disturbance] - row[applied]) > 1e-9
            parts.append(f"{name} e {row[error]:+.4f} rad {shown.format(row[applied])}"
                         f"{' SAT' if saturated else '    '}")
        if self._live is not None:
            try:
                overruns = (self._live() or {}).get("overruns")
            except Exception:  # noqa: BLE001 - the statistics are optional here
                overruns = None
            if isinstance(overruns, (int, float)):
                parts.append(f"overruns {overruns:g}")
        return " | ".join(parts)

    def _show(self) -> None:
        row = self._row
        if row is not None:
            width = shutil.get_terminal_size((100, 24)).columns - 1
            self.stream.write("\r" + self.line(row)[:width] + "\x1b[K")
            self.stream.flush()

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self._show()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="rtloop-progress", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread and leave the last state on its own line."""
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join()
        self._thread = None
        self._show()
        if self._row is not None:
            self.stream.write("\n")
            self.stream.flush()
