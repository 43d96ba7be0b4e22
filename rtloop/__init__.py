"""rtloop: real-time data-acquisition control loops with hardware-in-the-loop emulation.

The first controller is the robust adaptive controller (RAC) of Izadbakhsh & Fateh, "Real-time
robust adaptive control of robots subjected to actuator voltage constraint", Nonlinear Dynamics
(2014). Equation numbers in docstrings, "eq. (n)", are the paper's.

The public Python API is what this module exports (:data:`__all__`), and the plugin author's
kit :mod:`rtloop.testing`:

- :func:`run` (``rtloop run`` from Python: a path or a dict config, its :class:`RunResult`
  with the summary, the rows and the log), :func:`load_config`, :func:`read_log`;
- the base classes of the kinds a config names, built in or a plugin's: :class:`Controller`
  (with :class:`ParameterLayout` for its numeric form; a law across the joints subclasses
  ``JointsController`` where this version has it), :class:`Driver` (its :class:`Sample`),
  :class:`Plant`, :class:`Signal`; what each requires is in its docstring. A plugin is
  registered as an entry point of the group ``rtloop.controllers``, ``rtloop.drivers``,
  ``rtloop.plants`` or ``rtloop.signals``, or named in a config as ``"package.module:Class"``
  (:mod:`rtloop.settings.registry`);
- :func:`setting` and :class:`Section`, to declare and read a kind's keys;
  :class:`ConfigError` and :class:`ExitCode`.

Everything else (the subpackages ``rtloop.core``, ``rtloop.runner``, ``rtloop.config``, ...) is
internal: it may change from one version to the next. The names above are imported on first
use, so that ``import rtloop`` (which every command does) stays light.

A config is trusted like code: a plugin's name or an import path in it imports and runs that
code, in every process of the run (README, "Security").
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

# name -> the module it is defined in, imported on first use
_EXPORTS = {
    "run": "rtloop.runner.api", "RunResult": "rtloop.runner.api",
    "load_config": "rtloop.runner.api", "read_log": "rtloop.runner.runlog",
    "Controller": "rtloop.control.base", "ParameterLayout": "rtloop.control.base",
    "JointsController": "rtloop.control.base",
    "Driver": "drivers.base", "Sample": "drivers.base",
    "Plant": "emulator.plant", "Signal": "rtloop.control.signals",
    "setting": "rtloop.settings.declare", "Section": "rtloop.settings.declare",
    "ConfigError": "rtloop.errors", "ExitCode": "rtloop.errors",
}
_SUBMODULES = ("testing",)

__all__ = ["ConfigError", "Controller", "Driver", "ExitCode", "ParameterLayout", "Plant",
           "RunResult", "Sample", "Section", "Signal", "__version__", "load_config",
           "read_log", "run", "setting"]

if TYPE_CHECKING:
    from drivers.base import Driver, Sample
    from emulator.plant import Plant
    from rtloop.control.base import Controller, ParameterLayout
    from rtloop.control.signals import Signal
    from rtloop.errors import ConfigError, ExitCode
    from rtloop.runner.api import RunResult, load_config, run
    from rtloop.runner.runlog import read_log
    from rtloop.settings.declare import Section, setting


def __getattr__(name: str) -> Any:
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'rtloop' has no attribute {name!r}")
    try:
        value = getattr(importlib.import_module(module), name)
    except AttributeError:
        raise AttributeError(f"rtloop.{name}: this version of rtloop has no {name} "
                             f"(in {module})") from None
    globals()[name] = value  # looked up once
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS, *_SUBMODULES})
