"""The import structure: zero import cycles among the project's modules, and the layers of
pyproject.toml's import-linter contracts kept (the same check as `lint-imports` in .ci/run).

Every import counts, the lazy ones inside functions too (they run, later); only those under
``if TYPE_CHECKING:`` do not.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import grimp
import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("rtloop", "drivers", "emulator")


def import_cycles(graph: grimp.ImportGraph) -> list[list[str]]:
    """Every strongly connected group of two or more modules (Tarjan), each sorted; a module
    that imports itself counts too."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(module: str) -> None:  # recursive: the project has ~60 modules
        index[module] = low[module] = len(index)
        stack.append(module)
        on_stack.add(module)
        for imported in sorted(graph.find_modules_directly_imported_by(module)):
            if imported not in index:
                visit(imported)
                low[module] = min(low[module], low[imported])
            elif imported in on_stack:
                low[module] = min(low[module], index[imported])
        if low[module] == index[module]:
            group = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                group.append(member)
                if member == module:
                    break
            if len(group) > 1 or graph.direct_import_exists(importer=module, imported=module):
                cycles.append(sorted(group))

    for module in sorted(graph.modules):
        if module not in index:
            visit(module)
    return cycles


def project_graph() -> grimp.ImportGraph:
    return grimp.build_graph(*PACKAGES, exclude_type_checking_imports=True, cache_dir=None)


def test_the_cycle_finder_finds_cycles_and_only_cycles():
    graph = grimp.ImportGraph()
    for importer, imported in (("a", "b"), ("b", "c"), ("c", "a"), ("c", "d"), ("e", "e"),
                               ("f", "d")):
        graph.add_import(importer=importer, imported=imported)
    assert sorted(import_cycles(graph)) == [["a", "b", "c"], ["e"]]


def test_no_import_cycles_among_the_project_modules():
    graph = project_graph()
    assert len(graph.modules) > 40  # the whole project was read
    cycles = import_cycles(graph)
    assert cycles == [], "import cycles: " + "; ".join(" <-> ".join(c) for c in cycles)


def test_the_import_contracts_hold(monkeypatch):
    lint = pytest.importorskip("importlinter.cli")
    monkeypatch.chdir(ROOT)
    monkeypatch.setenv("NO_COLOR", "1")
    assert os.path.exists("pyproject.toml")
    assert lint.lint_imports(no_cache=True) == 0  # the broken contract is printed above


def imported_by(statement: str) -> set[str]:
    """The project's modules a fresh interpreter has loaded after ``statement``."""
    code = (f"import sys; {statement}; print(' '.join(m for m in sys.modules "
            f"if m.split('.')[0] in {PACKAGES!r}))")
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return set(done.stdout.split())


def test_a_real_hardware_driver_loads_without_the_emulator():
    """What runs, not only what the contracts read: importing the daq or CAN backend (or the
    package) loads nothing of the emulator (the registry, which the in-process backend brings
    the rig's physics into, is imported only to make a driver)."""
    loaded = imported_by("import drivers, drivers.daq, drivers.can")
    assert {"drivers.daq", "drivers.can"} <= loaded
    assert not {m for m in loaded if m.split(".")[0] == "emulator"}, sorted(loaded)


def test_the_emulator_loads_nothing_of_the_controller():
    loaded = imported_by("import emulator.server, emulator.can_server")
    assert "emulator.server" in loaded
    controller = {m for m in loaded if m.split(".")[0] == "drivers"
                  or m in ("rtloop.config.schema", "rtloop.core.loop", "rtloop.core.clock",
                           "rtloop.identify.estimator")
                  or m == "rtloop.control" or m.startswith("rtloop.control.")}
    assert not controller, sorted(controller)
