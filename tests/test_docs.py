"""The docs site: its reference pages are generated from the code (docs/gen_parts.py), so each
declared table, command, option, exit code, endpoint and import contract appears on its page
without editing one; and the site builds with every warning an error (.ci/run builds it too,
after installing the `docs` extra; here the build runs where mkdocs is installed)."""

from __future__ import annotations

import importlib.util
import os
import re
import shlex
import shutil
import subprocess
import sys
import tomllib

import pytest

from rtloop.errors import ExitCode
from rtloop.settings.declare import key_reference
from rtloop.system import endpoints
from rtloop.tools import compare
from rtloop.tools.cli import build_parser
from rtloop.tools.key_tables import TABLES
from runs import ROOT

DOCS = ROOT / "docs"


def _load_parts():
    spec = importlib.util.spec_from_file_location("gen_parts", DOCS / "gen_parts.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


parts = _load_parts()


def _pages() -> dict[str, str]:
    return {str(p.relative_to(DOCS)): p.read_text(encoding="utf-8")
            for p in sorted(DOCS.rglob("*.md"))}


def test_every_declared_table_is_on_the_configuration_page_as_rtloop_settings_prints_it():
    page = parts.fill(_pages()["reference/config.md"])
    for table, cls in TABLES.items():
        assert f"```toml\n{key_reference(table, cls)}\n```" in page, table
        assert f"Declared by `{cls.__module__}.{cls.__qualname__}`" in page


def test_no_page_pastes_a_key_reference_by_hand():
    """A key's default, doc and bounds come from its declaration alone: a hand-copied line of
    `rtloop settings` (``key = value  # doc (bounds)``) in a page or the README would go stale."""
    pasted = re.compile(r"^#? ?\w+ (= .+|\((required|unset)\)) +# .*\((>|>=|<|<=|one of|at least"
                        r"|\d+ elements)[ ;)]", re.M)
    for name, text in {"README.md": (ROOT / "README.md").read_text(), **_pages()}.items():
        found = pasted.search(text)
        assert found is None, f"{name}: {found.group(0)!r}: use <!-- rtloop:keys TABLE -->"
    generated = parts.fill("<!-- rtloop:keys run.realtime -->")
    assert pasted.search(generated)  # what the check looks for is what the generator writes


PLACEHOLDER = re.compile(r"\[-|\.\.\.|\$|\b[A-Z]{4,}\b|/abs/path")


def _commands_in_code_blocks() -> list[tuple[str, list[str]]]:
    """Every ``rtloop ...`` line of a fenced code block in the README and the pages (a trailing
    backslash joins the next line; a comment is cut), as (where, argv); synopses (``[...]``,
    ``CONFIG``) and placeholders (``....``, ``$VAR``, ``HOST``, ``/abs/path``) left out."""
    texts = {"README.md": (ROOT / "README.md").read_text(), **_pages()}
    found = []
    for name, text in texts.items():
        for block in re.findall(r"^ *```(?:sh|text)?\n(.*?)^ *```$", text, re.M | re.S):
            joined = re.sub(r"\\\n\s*", " ", block)
            for line in joined.splitlines():
                line = line.strip()
                if not line.startswith("rtloop ") or PLACEHOLDER.search(line):
                    continue
                argv = shlex.split(line.split("  #")[0])
                found.append((f"{name}: {line}", argv[1:]))
    return found


def test_every_command_the_docs_show_parses_and_its_config_and_overrides_load(tmp_path):
    """Each command as the README or a page writes it: the real parser takes it, and a run's
    config with its ``--set`` overrides loads (every key exists, every value is in bounds; the
    example package's configs with the package installed, as its page says)."""
    from plugins import lab_installed

    with lab_installed(tmp_path):
        _check_commands()


def _check_commands() -> None:
    from rtloop.config.schema import load_config
    from rtloop.identify.config import load_identify_config

    commands = _commands_in_code_blocks()
    assert len(commands) >= 40
    parser = build_parser()
    loaded = 0
    for where, argv in commands:
        try:
            args = parser.parse_args(argv)
        except SystemExit:
            pytest.fail(f"{where}: rtloop's parser refuses it")
        config = getattr(args, "config", None)
        overrides = list(getattr(args, "set", None) or [])
        if args.command == "identify":
            load_identify_config(ROOT / config, overrides)
            loaded += 1
        elif args.command in ("run", "bringup", "emulator"):
            load_config(ROOT / config, overrides)
            loaded += 1
        elif args.command == "compare":
            cases = compare.expand_cases([str(ROOT / c) for c in args.configs],
                                         args.variant or [], args.sweep or [], overrides)
            for case in cases:
                load_config(case.config, case.overrides)
                loaded += 1
    assert loaded >= 20


def test_a_how_to_page_shows_the_keys_of_the_tables_it_names():
    text = parts.fill("<!-- rtloop:keys driver.comedi run.realtime -->")
    assert key_reference("driver.comedi", TABLES["driver.comedi"]) in text
    assert key_reference("run.realtime", TABLES["run.realtime"]) in text
    with pytest.raises(ValueError, match="no declared table 'driver.nope'"):
        parts.fill("<!-- rtloop:keys driver.nope -->")


def test_every_command_and_every_option_is_on_the_commands_page():
    page = parts.fill(_pages()["reference/cli.md"])
    commands = build_parser()._subparsers._group_actions[0].choices
    assert len(commands) >= 13
    for name, sub in commands.items():
        start = page.index(f"## rtloop {name} ")
        end = page.find("\n## ", start + 1)
        section = page[start:end if end != -1 else None]
        assert f"usage: rtloop {name}" in section, name
        for action in sub._actions:
            for option in action.option_strings:
                if option not in ("-h", "--help"):
                    assert f"`{option}" in section, f"rtloop {name} {option}"
            if action.help and not action.option_strings:
                assert parts.escape(action.help.split(",")[0]) in section, (name, action.dest)


def test_every_exit_code_is_on_its_page_with_its_reason():
    page = parts.fill(_pages()["reference/exit-codes.md"])
    for code in ExitCode:
        row = re.search(rf"^\| {code.value} \| `{code.name}` \| (.+) \|$", page, re.M)
        assert row and len(row.group(1)) > 10, code


def test_every_default_endpoint_is_on_its_page_with_the_key_that_moves_it():
    page = parts.fill(_pages()["reference/endpoints.md"])
    for name in ("TELEMETRY", "CONTROL", "DAQ_EMULATOR", "CAN_EMULATOR_PORT"):
        row = re.search(rf"^\| `{name}` \| `{getattr(endpoints, name)}` \| (.*) \|$", page, re.M)
        assert row, name
        assert "[" in row.group(1), f"{name}: its comment names the key that moves it"
    for service in endpoints.SERVICES:
        assert f"| `{service}` |" in page


def test_the_api_page_documents_what_rtloop_exports_and_the_base_classes():
    page = parts.fill(_pages()["reference/api.md"])
    import rtloop

    for name in getattr(rtloop, "__all__", []):
        assert f"::: rtloop.{name}\n" in page
    for path in ("rtloop.control.base.Controller", "drivers.base.Driver",
                 "emulator.plant.Plant", "rtloop.control.signals.Signal"):
        assert f"::: {path}\n" in page
        module, _, name = path.rpartition(".")
        assert isinstance(getattr(importlib.import_module(module), name), type)


def test_the_layers_are_pyprojects_import_contracts():
    text = parts.layers()
    contracts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    for contract in contracts["contracts"]:
        assert f"**{contract['name']}**" in text
    for package in ("rtloop.tools", "rtloop.runner", "rtloop.core", "rtloop.settings",
                    "drivers", "emulator", "rtloop.errors"):
        assert re.search(rf"^\| \d+ \| `{re.escape(package)}` \| \w", text, re.M), package


def test_the_readmes_links_to_the_docs_reach_their_pages():
    """mkdocs checks the pages' links; the README is no page of the site, so its links here."""
    links = re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", (ROOT / "README.md").read_text())
    assert len(links) >= 15
    for link in links:
        assert (ROOT / link).is_file(), link
    assert {f"docs/{page}" for page in _pages() if page.startswith(("how-to/", "explanation/"))} \
        <= set(links)  # every guide and explanation is linked from the README


def test_an_unknown_generated_part_fails_the_build():
    with pytest.raises(ValueError, match="unknown generated part rtloop:nope"):
        parts.fill("# A page\n\n<!-- rtloop:nope -->\n", "x.md")


def test_the_docstrings_sphinx_roles_become_code():
    assert parts.plain_roles("see :class:`~rtloop.core.loop.Loop` and :func:`setting`") == \
        "see `rtloop.core.loop.Loop` and `setting`"


def test_every_generated_part_a_page_asks_for_exists():
    asked = {m.group(1) for text in _pages().values() for m in parts.MARKER.finditer(text)}
    assert asked <= set(parts.PARTS)
    assert {"config", "cli", "exit-codes", "endpoints", "api", "layers"} <= asked


@pytest.mark.slow
def test_the_docs_site_builds_with_every_warning_an_error(tmp_path):
    mkdocs = shutil.which("mkdocs", path=os.path.dirname(sys.executable))
    if mkdocs is None:
        pytest.skip("mkdocs is not installed (pip install -e '.[docs]'); .ci/run builds it")
    site = tmp_path / "site"
    done = subprocess.run([mkdocs, "build", "--strict", "--site-dir", str(site)], cwd=ROOT,
                          capture_output=True, text=True, timeout=600,
                          env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert done.returncode == 0, done.stderr[-4000:]
    assert "WARNING" not in done.stderr
    pages = {str(p.relative_to(site)) for p in site.rglob("index.html")}
    for page in _pages():
        name = page.removesuffix(".md")
        assert ("index.html" if name == "index" else f"{name}/index.html") in pages, page
    api = (site / "reference" / "api" / "index.html").read_text()
    assert "clamp_feedback" in api and "voltage_bounds" in api  # the docstrings rendered
