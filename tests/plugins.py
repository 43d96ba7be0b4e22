"""Test helper: the demo plugin package (tests/plugin_package) installed into a directory of
its own, as pip installs a package: the package and a ``*.dist-info`` with its METADATA and
``entry_points.txt``, found through ``sys.path`` (``PYTHONPATH`` for a child process).
Nothing of rtloop is edited, and no ``.pth`` file is involved."""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
from collections.abc import Iterator
from pathlib import Path

from runs import ROOT

PACKAGE = Path(__file__).resolve().parent / "plugin_package" / "rtloop_demo_plugins"
NAME = "rtloop_demo_plugins"

ENTRY_POINTS = {
    "rtloop.controllers": {"state_feedback": f"{NAME}.controllers:StateFeedback",
                           "faulty": f"{NAME}.controllers:Faulty",
                           "nostep": f"{NAME}.broken:NoStep",
                           "ghost": f"{NAME}.ghost:Ghost"},
    "rtloop.drivers": {"loopback_servo": f"{NAME}.drivers:LoopbackServo"},
    "rtloop.plants": {"msd": f"{NAME}.plants:MassSpringDamper"},
    "rtloop.signals": {"square": f"{NAME}.signals:Square"},
}

# The import paths of the same kinds (for a config that names them without an entry point).
PATHS = {"controller": f"{NAME}.controllers:StateFeedback",
         "driver": f"{NAME}.drivers:LoopbackServo",
         "plant": f"{NAME}.plants:MassSpringDamper",
         "signal": f"{NAME}.signals:Square"}


def install(directory: Path, entry_points: bool = True) -> Path:
    """The demo package copied into ``directory/site`` (returned), with its ``dist-info``
    (entry points) unless ``entry_points`` is False (its kinds then resolve by import path
    only)."""
    site = directory / ("site" if entry_points else "site-no-entry-points")
    shutil.copytree(PACKAGE, site / NAME, ignore=shutil.ignore_patterns("__pycache__"))
    if entry_points:
        info = site / f"{NAME}-0.1.dist-info"
        info.mkdir()
        (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {NAME}\nVersion: 0.1\n")
        (info / "entry_points.txt").write_text("".join(
            f"[{group}]\n" + "".join(f"{name} = {target}\n" for name, target in points.items())
            + "\n" for group, points in ENTRY_POINTS.items()))
    return site


def environment(site: Path) -> dict[str, str]:
    """The environment of a child process that finds the installed package (and rtloop)."""
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(ROOT)])}


@contextlib.contextmanager
def on_sys_path(site: Path) -> Iterator[None]:
    """While inside, ``site`` is on this process's ``sys.path`` and the registries see it;
    after, neither the package nor anything loaded from it remains."""
    from rtloop.settings.registry import REGISTRIES

    sys.path.insert(0, str(site))
    for registry in REGISTRIES.values():
        registry.refresh()
    try:
        yield
    finally:
        sys.path.remove(str(site))
        for name in [m for m in sys.modules if m == NAME or m.startswith(f"{NAME}.")]:
            del sys.modules[name]
        for registry in REGISTRIES.values():
            registry.refresh()
