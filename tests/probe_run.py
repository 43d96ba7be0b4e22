"""Test helper: ``rtloop run`` in this process, observed from inside the loop's process.

``python tests/probe_run.py PROBE.json [--sample K,K,...] [--mark A:B] [--ticks-fd FD] -- ARGS``
runs ``rtloop.tools.cli.main(ARGS)`` unchanged, with ``Loop.tick`` wrapped so that, from inside the
loop process while the run is going on:

- at each tick of ``--sample`` it notes the Python threads (``threading.enumerate()``), the OS
  tasks (``/proc/self/task/*/comm``), the open sockets (``/proc/self/fd``) and VmHWM;
- for the ticks A <= k < B of ``--mark`` it calls ``os.stat("/rtloop-probe-mark/K")`` before the
  tick, a marker an strace of the process can find (the stat fails: nothing else happens);
- with ``--ticks-fd`` it writes each tick number whose ``driver.write`` returned (8 bytes) to
  that fd, so that a test that SIGKILLs the run knows which ticks reached the driver, and -1
  once ``driver.safe_stop`` returned.

PROBE.json gets ``{"pid", "exit_code", "samples": [...], "vm_hwm_kb", "last_written"}`` when
main returns (``last_written``: the driver's last voltages, after its safe stop).
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import sys
import threading
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from rtloop.tools.cli import main  # noqa: E402, I001 - first, as the rtloop command imports it
from rtloop.core import loop as loop_module  # noqa: E402


def tasks() -> list[str]:
    out = []
    for task in sorted(Path("/proc/self/task").iterdir()):
        out.append((task / "comm").read_text().strip())
    return out


def sockets() -> list[str]:
    out = []
    for fd in Path("/proc/self/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:"):
            out.append(target)
    return out


def vm_hwm_kb() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1])
    return -1


def probe() -> int:
    argv = sys.argv[1:]
    split = argv.index("--")
    parser = argparse.ArgumentParser()
    parser.add_argument("out")
    parser.add_argument("--sample", default="")
    parser.add_argument("--mark", default="")
    parser.add_argument("--ticks-fd", type=int)
    opts = parser.parse_args(argv[:split])
    run_args = argv[split + 1:]
    sample = {int(k) for k in opts.sample.split(",") if k}
    mark = range(*map(int, opts.mark.split(":"))) if opts.mark else range(0)
    samples: list[dict] = []
    original_tick = loop_module.Loop.tick
    ticks_fd = opts.ticks_fd
    pack = struct.Struct("<q").pack
    current = [0]
    drivers: list = []

    def tick(self: loop_module.Loop, k: int) -> None:
        if k in mark:
            try:
                os.stat(f"/rtloop-probe-mark/{k}")
            except OSError:
                pass
        if k in sample:
            samples.append({"tick": k, "threads": [t.name for t in threading.enumerate()],
                            "tasks": tasks(), "sockets": sockets(), "vm_hwm_kb": vm_hwm_kb()})
        current[0] = k
        if not drivers:
            drivers.append(self.driver)
        if ticks_fd is not None and not hasattr(self.driver, "_probe_write"):
            write = self.driver._probe_write = self.driver.write
            safe_stop = self.driver.safe_stop

            def written(voltages: object) -> None:
                write(voltages)
                os.write(ticks_fd, pack(current[0]))  # reached the driver, not yet logged

            def stopped() -> object:
                account = safe_stop()
                os.write(ticks_fd, pack(-1))
                return account
            self.driver.write = written
            self.driver.safe_stop = stopped
        original_tick(self, k)

    loop_module.Loop.tick = tick  # type: ignore[method-assign]
    code = main(run_args)
    last = list(getattr(drivers[0], "last_written", [])) if drivers else None
    Path(opts.out).write_text(json.dumps({"pid": os.getpid(), "exit_code": code,
                                          "samples": samples, "vm_hwm_kb": vm_hwm_kb(),
                                          "last_written": last}))
    return code


if __name__ == "__main__":
    sys.exit(probe())
