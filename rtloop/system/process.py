"""What an rtloop process asks of the OS for itself: the stop signals, the wake-up latency, the
end of its parent. One helper each, for the run, ``rtloop identify`` and every emulator.

- :func:`on_stop_signals`: while inside, SIGINT, SIGTERM and SIGHUP call a handler with the
  signal's name (the run asks its loop for a safe stop; an emulator leaves its serving loop);
  the previous handlers come back on the way out.
- :func:`hold_dma_latency`: ask the kernel for 0 us wake-up latency (PM QoS) while the returned
  file stays open: idle CPUs then poll instead of halting (deep C-states cost tens of us of
  wake-up, and on a VM a link round trip 3-4x).
- :func:`parent_watch`: a check that says when the process that started this one has ended (a
  child emulator then stops, ``--exit-with-parent``).
"""

from __future__ import annotations

import os
import signal
import struct
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import BinaryIO

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
DMA_LATENCY_PATH = "/dev/cpu_dma_latency"


@contextmanager
def on_stop_signals(handler: Callable[[str], None]) -> Iterator[None]:
    """While inside, each of :data:`STOP_SIGNALS` calls ``handler(name)`` (e.g. "SIGTERM"); an
    exception the handler raises comes out of whatever the main thread was blocked in. In
    another thread (``rtloop.run`` from a worker thread), where Python takes no signal
    handler, nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def on_signal(signum: int, _frame: object) -> None:
        handler(signal.Signals(signum).name)

    previous = {s: signal.signal(s, on_signal) for s in STOP_SIGNALS}
    try:
        yield
    finally:
        for s, old in previous.items():
            signal.signal(s, old)


def hold_dma_latency(path: str = DMA_LATENCY_PATH) -> BinaryIO:
    """Open ``path`` and write 0 (us): the request holds until the file is closed. Raises
    OSError where it is refused (no permission, no such device)."""
    f = open(path, "wb", buffering=0)  # noqa: SIM115 - held open while it applies
    try:
        f.write(struct.pack("i", 0))
    except OSError:
        f.close()
        raise
    return f


def parent_watch() -> Callable[[], bool]:
    """A check, cheap enough to call in a serving loop, that is true once the process that
    started this one has ended (this one was handed to another parent)."""
    parent = os.getppid()
    return lambda: os.getppid() != parent


def online_cpus(path: str = "/sys/devices/system/cpu/online") -> set[int]:
    """The CPUs the kernel has online (``0-3,6``), whatever this process's affinity mask: a
    child that inherited its parent's pinning can still place itself on the others. Falls back
    to this process's mask where the file cannot be read."""
    try:
        with open(path) as f:
            text = f.read().strip()
        cpus: set[int] = set()
        for part in text.split(","):
            first, _, last = part.partition("-")
            cpus.update(range(int(first), int(last or first) + 1))
        return cpus
    except (OSError, ValueError):
        return os.sched_getaffinity(0)
