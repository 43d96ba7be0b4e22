"""Writing a drive's DBC file from its command line: the text, or a one-line error (exit 2)."""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from pathlib import Path


def write_dbc(text_of: Callable[[], str], out: str | None, name: str, ids: Sequence[int],
              who: str) -> int:
    """Write ``text_of()`` to ``out`` (``-``: stdout; unset: ``NAME_ID_ID....dbc`` here); a
    ValueError of the text or an unwritable file is one line naming ``who``, exit 2."""
    try:
        text = text_of()
    except ValueError as exc:
        print(f"{who}: {exc}", file=sys.stderr)
        return 2
    out = out or f"{name}_{'_'.join(map(str, dict.fromkeys(ids)))}.dbc"
    if out == "-":
        sys.stdout.write(text)
        return 0
    try:
        Path(out).write_text(text, encoding="ascii")
    except OSError as exc:
        print(f"{who}: cannot write {out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0
