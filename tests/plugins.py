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


def on_sys_path(site: Path) -> contextlib.AbstractContextManager[None]:
    """While inside, ``site`` is on this process's ``sys.path`` and the registries see it;
    after, neither the package nor anything loaded from it remains."""
    return _on_path(site, NAME)


@contextlib.contextmanager
def _on_path(site: Path, name: str) -> Iterator[None]:
    from rtloop.settings.registry import REGISTRIES

    sys.path.insert(0, str(site))
    for registry in REGISTRIES.values():
        registry.refresh()
    try:
        yield
    finally:
        sys.path.remove(str(site))
        for module in [m for m in sys.modules if m == name or m.startswith(f"{name}.")]:
            del sys.modules[module]
        for registry in REGISTRIES.values():
            registry.refresh()


LAB = ROOT / "examples" / "rtloop-lab"


def install_lab(directory: Path) -> Path:
    """examples/rtloop-lab installed into ``directory/lab-site`` (returned) as pip installs it:
    its package and a dist-info with the entry points its pyproject.toml declares."""
    import tomllib

    project = tomllib.loads((LAB / "pyproject.toml").read_text())["project"]
    site = directory / "lab-site"
    shutil.copytree(LAB / "src" / "rtloop_lab", site / "rtloop_lab",
                    ignore=shutil.ignore_patterns("__pycache__"))
    info = site / f"rtloop_lab-{project['version']}.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {project['name']}\n"
                                   f"Version: {project['version']}\n")
    (info / "entry_points.txt").write_text("".join(
        f"[{group}]\n" + "".join(f"{name} = {target}\n" for name, target in points.items())
        + "\n" for group, points in project["entry-points"].items()))
    return site


@contextlib.contextmanager
def lab_installed(directory: Path) -> Iterator[None]:
    """While inside, rtloop-lab is installed for this process and every process it starts
    (``sys.path``, ``PYTHONPATH``), unless it already is (``pip install -e
    examples/rtloop-lab``); after, nothing of it remains."""
    import importlib.metadata

    if "lqr" in {e.name for e in importlib.metadata.entry_points(group="rtloop.controllers")}:
        yield
        return
    site = install_lab(directory)
    before = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(site), before) if p)
    try:
        with _on_path(site, "rtloop_lab"):
            yield
    finally:
        if before is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = before
