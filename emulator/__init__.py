"""The hardware-in-the-loop side, runnable as its own process (``rtloop emulator CONFIG`` or
``python -m emulator CONFIG``): the rig's physics (:mod:`emulator.plant`,
:mod:`emulator.sensors`, :mod:`emulator.output`), the PCL-818L-style card behind its link
(:mod:`emulator.daq_card`, :mod:`emulator.server`) and the VESC drives behind a socketcand
server (:mod:`emulator.can_drive`, :mod:`emulator.can_server`). Like real hardware it knows
nothing of the controller: it reads its part of the run's config (:mod:`emulator.config`) and
speaks its link's protocol (:mod:`rtloop.wire`).

The command line of ``rtloop emulator`` and ``python -m emulator`` (:func:`add_arguments`) is
here, light, so that the ``rtloop`` command builds its parser without the emulator's physics."""

from __future__ import annotations

from typing import Any

from rtloop.system import endpoints


def add_arguments(parser: Any) -> None:
    """The command line of ``rtloop emulator`` and ``python -m emulator``."""
    parser.add_argument("config", help="the run's TOML config ([plant], [run], [emulator])")
    parser.add_argument("--endpoint", help="override [emulator] endpoint (default "
                                           f"{endpoints.DAQ_EMULATOR}), e.g. ipc:///tmp/daq.ipc")
    parser.add_argument("--clock", choices=("lockstep", "realtime"), help="override run.clock")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="override any config key, as for rtloop run (repeatable)")
    parser.add_argument("--exit-with-parent", action="store_true",
                        help="stop when the process that started this one ends")
    parser.add_argument("--config-name", metavar="PATH",
                        help="the config's original path, for messages and relative paths "
                             "(when CONFIG is a launcher's copy of it)")
