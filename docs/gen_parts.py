"""The generated parts of the docs site, written at build time from the code (an MkDocs hook).

A page asks for a part with an HTML comment alone on its line; the hook replaces it with
Markdown made from the code that the command line and the tests use, so that the reference
follows the code without editing a page:

- ``<!-- rtloop:config -->``: every declared table (``rtloop.tools.key_tables.TABLES``) as
  ``rtloop settings`` prints it, grouped by its first key;
- ``<!-- rtloop:keys TABLE ... -->``: the named tables alone (a how-to's own keys);
- ``<!-- rtloop:cli -->``: every command of ``rtloop`` (``rtloop.tools.cli.build_parser``);
- ``<!-- rtloop:exit-codes -->``: ``rtloop.errors.ExitCode``, each code with its comment;
- ``<!-- rtloop:endpoints -->``: the defaults and service names of ``rtloop.system.endpoints``;
- ``<!-- rtloop:api -->``: mkdocstrings directives for what ``rtloop`` exports and the base
  classes of the kinds;
- ``<!-- rtloop:layers -->``: the import contracts of pyproject.toml, each package with the
  first paragraph of its docstring.

An unknown part fails the build. The functions need rtloop alone (not MkDocs), so the tests
call them directly.
"""

from __future__ import annotations

import argparse
import ast
import inspect
import io
import os
import re
import tokenize
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
MARKER = re.compile(r"^<!-- rtloop:([a-z-]+)((?: [^ \n]+)*) -->$", re.M)
ROLE = re.compile(r":(?:py:)?(?:class|func|meth|data|attr|mod|exc|obj|const):`~?([^`]+)`")

# The base classes a new kind subclasses, documented from their docstrings.
BASE_CLASSES = ("rtloop.control.base.Controller", "drivers.base.Driver", "emulator.plant.Plant",
                "rtloop.control.signals.Signal")


def plain_roles(text: str) -> str:
    """``text`` with its Sphinx roles as Markdown code spans (the docstrings use both)."""
    return ROLE.sub(r"`\1`", text)


def first_paragraph(doc: str | None) -> str:
    """The first paragraph of a docstring, on one line, its roles and reST literals as
    Markdown code."""
    if not doc:
        return ""
    text = " ".join(inspect.cleandoc(doc).split("\n\n")[0].split())
    return re.sub(r"``(.+?)``", r"`\1`", plain_roles(text))


def escape(text: str) -> str:
    """``text`` safe in a Markdown table cell: outside its code spans, ``|`` ``<`` ``*`` ``_``
    escaped."""
    parts = text.split("`")
    if len(parts) % 2 == 0:  # an unpaired backtick: no code spans
        parts = [text]
    for i in range(0, len(parts), 2):
        parts[i] = (parts[i].replace("\\", "\\\\").replace("|", "\\|").replace("<", "&lt;")
                    .replace("*", "\\*").replace("_", "\\_"))
    return "`".join(parts)


def _trailing_comments(source: str) -> dict[str, str]:
    """``NAME = ...  # comment`` lines of ``source``: the comment of each assigned name."""
    comments: dict[str, str] = {}
    name, depth = None, 0
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.NAME and name is None and depth == 0 and tok.start[1] in (0, 4):
            name = tok.string
        elif tok.type == tokenize.OP and tok.string in "([{":
            depth += 1
        elif tok.type == tokenize.OP and tok.string in ")]}":
            depth -= 1
        elif tok.type == tokenize.COMMENT and name is not None:
            comments.setdefault(name, tok.string.lstrip("#").strip())
        elif tok.type in (tokenize.NEWLINE, tokenize.NL) and depth == 0:
            name = None
    return comments


# ---------------------------------------------------------------------------- the config keys


def table_group(table: str) -> str:
    """The section a table is listed under: its first key (``signal.*`` with the joints')."""
    first = table.split(".")[0]
    return "joints" if first == "signal" else first


def config_keys(tables: list[str] | None = None, heading: str = "###") -> str:
    """The key reference of ``tables`` (all by default): per table a heading, the first
    paragraph of its declaring class's docstring and the TOML ``rtloop settings`` prints."""
    from rtloop.settings.declare import key_reference
    from rtloop.tools.key_tables import TABLES

    names = tables or list(TABLES)
    out = []
    for name in names:
        if name not in TABLES:
            raise ValueError(f"rtloop:keys: no declared table {name!r}")
        cls = TABLES[name]
        anchor = name.replace(".", "-").lower()
        out += [f"{heading} `[{name}]` {{ #{anchor} }}", "",
                first_paragraph(cls.__doc__),
                "", f"Declared by `{cls.__module__}.{cls.__qualname__}`.", "",
                "```toml", key_reference(name, cls), "```", ""]
    return "\n".join(out)


def config_reference() -> str:
    """Every declared table, grouped by section (in the order ``TABLES`` first names them)."""
    from rtloop.tools.key_tables import TABLES

    groups: dict[str, list[str]] = {}
    for name in TABLES:
        groups.setdefault(table_group(name), []).append(name)
    out = []
    for group, names in groups.items():
        out += [f"## {group}", "", config_keys(names)]
    return "\n".join(out)


# ---------------------------------------------------------------------------- the commands


def _commands(parser: argparse.ArgumentParser) -> list[tuple[str, str, argparse.ArgumentParser]]:
    """The sub-commands of ``parser``: name, one-line help, parser."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help or "" for a in action._choices_actions}
            return [(name, helps.get(name, ""), sub) for name, sub in action.choices.items()]
    return []


def _argument_rows(parser: argparse.ArgumentParser) -> list[str]:
    formatter = parser._get_formatter()
    rows = []
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        invocation = formatter._format_action_invocation(action)
        text = formatter._expand_help(action) if action.help else ""
        rows.append(f"| `{invocation}` | {escape(text)} |")
    return rows


def cli_reference() -> str:
    """Every command of ``rtloop``: its help line, usage and a table of its arguments."""
    from rtloop.tools.cli import build_parser

    saved = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "100"  # argparse wraps the usage to the terminal's width
    try:
        parser = build_parser()
        out = ["```text", parser.format_help().rstrip(), "```", ""]
        for name, text, sub in _commands(parser):
            out += [f"## rtloop {name} {{ #{name} }}", "", escape(text[:1].upper() + text[1:]) +
                    ".", "", "```text", sub.format_usage().strip(), "```", ""]
            rows = _argument_rows(sub)
            if rows:
                out += ["| argument | meaning |", "|---|---|", *rows, ""]
    finally:
        if saved is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = saved
    return "\n".join(out)


# ---------------------------------------------------------------------------- exit codes, endpoints


def exit_codes() -> str:
    """``ExitCode`` as a table: code, name, the comment beside it in rtloop/errors.py."""
    from rtloop import errors

    comments = _trailing_comments(inspect.getsource(errors.ExitCode))
    rows = [f"| {code.value} | `{code.name}` | {escape(comments.get(code.name, ''))} |"
            for code in errors.ExitCode]
    return "\n".join(["| code | name | reason |", "|---|---|---|", *rows])


def endpoint_reference() -> str:
    """The default endpoints (every upper-case constant of rtloop.system.endpoints with its
    comment) and the service names their replies carry."""
    from rtloop.system import endpoints

    comments = _trailing_comments(inspect.getsource(endpoints))
    constants = [(name, value) for name, value in vars(endpoints).items()
                 if name.isupper() and isinstance(value, str | int) and not name.endswith(
                     "_SERVICE")]
    rows = [f"| `{name}` | `{value}` | {escape(comments.get(name, ''))} |"
            for name, value in constants]
    services = [f"| `{service}` | {escape(words)} |" for service, words in
                endpoints.SERVICES.items()]
    return "\n".join(["| constant | default | what listens there, and the key or option that "
                      "moves it |", "|---|---|---|", *rows, "",
                      "Every reply of a request/reply service names its service; a client "
                      "that gets another's reply says what answered (exit 3):", "",
                      "| service | what it is |", "|---|---|", *services])


# ---------------------------------------------------------------------------- the Python API


def exported_names() -> list[str]:
    """What ``rtloop`` exports: its ``__all__``, else its public names that are not modules."""
    import rtloop

    names = getattr(rtloop, "__all__", None)
    if names is None:
        names = [n for n, v in vars(rtloop).items()
                 if not n.startswith("_") and not inspect.ismodule(v)]
    return list(names)


def api_reference() -> str:
    """mkdocstrings directives: rtloop's exports, then the base classes of the kinds."""
    names = exported_names()
    out = ["## `rtloop`", ""]
    if names:
        out += [f"::: rtloop.{name}\n" for name in names]
    else:
        out += ["`rtloop` itself exports only `__version__`; its API is in the modules below.",
                ""]
    out += ["## The base classes", ""]
    out += [f"::: {path}\n" for path in BASE_CLASSES]
    return "\n".join(out)


# ---------------------------------------------------------------------------- the layers


def _package_doc(package: str) -> str:
    init = ROOT.joinpath(*package.split(".")) / "__init__.py"
    module = ROOT.joinpath(*package.split(".")).with_suffix(".py")
    path = init if init.is_file() else module
    return first_paragraph(ast.get_docstring(ast.parse(path.read_text(encoding="utf-8"))))


def layers() -> str:
    """The import-linter contracts of pyproject.toml, the main layers each with its package's
    docstring (checked by ``lint-imports``: the map is the one CI enforces)."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    contracts = project["tool"]["importlinter"]["contracts"]
    out = []
    for contract in contracts:
        out += [f"**{contract['name']}** ({contract['type']})", ""]
        if contract["type"] == "layers" and "containers" not in contract:
            out += ["| layer | package | what lives there |", "|---|---|---|"]
            for n, layer in enumerate(contract["layers"], 1):
                for package in (p.strip() for p in layer.split("|")):
                    out.append(f"| {n} | `{package}` | {escape(_package_doc(package))} |")
        elif contract["type"] == "layers":
            for container in contract["containers"]:
                out += [f"{n}. " + ", ".join(f"`{container}.{p.strip()}`"
                                             for p in layer.split("|"))
                        for n, layer in enumerate(contract["layers"], 1)]
        elif contract["type"] == "forbidden":
            out.append(f"- `{'`, `'.join(contract['source_modules'])}` never import "
                       f"`{'`, `'.join(contract['forbidden_modules'])}`")
        else:
            out.append("- " + ", ".join(
                f"{k} " + ", ".join(f"`{x}`" for x in (v if isinstance(v, list) else [v]))
                for k, v in contract.items() if k not in ("name", "type")))
        out.append("")
    return "\n".join(out)


# ---------------------------------------------------------------------------- the hook

PARTS: dict[str, Callable[..., str]] = {
    "config": lambda: config_reference(),
    "keys": lambda *tables: config_keys(list(tables), heading="####"),
    "cli": lambda: cli_reference(),
    "exit-codes": lambda: exit_codes(),
    "endpoints": lambda: endpoint_reference(),
    "api": lambda: api_reference(),
    "layers": lambda: layers(),
}


def fill(markdown: str, page: str = "a page") -> str:
    """``markdown`` with every ``<!-- rtloop:PART ARGS -->`` replaced by its generated text."""

    def part(match: re.Match[str]) -> str:
        name, args = match.group(1), match.group(2).split()
        if name not in PARTS:
            raise ValueError(f"{page}: unknown generated part rtloop:{name} "
                             f"(one of {', '.join(PARTS)})")
        return PARTS[name](*args)

    return MARKER.sub(part, markdown)


def on_page_markdown(markdown: str, page: Any, **kwargs: Any) -> str:
    """MkDocs: fill the generated parts of each page before it is rendered (a part that
    cannot be made fails the build, in one line)."""
    from mkdocs.exceptions import PluginError

    try:
        return fill(markdown, page.file.src_uri)
    except (ValueError, KeyError) as exc:
        raise PluginError(f"{page.file.src_uri}: {exc}") from None

