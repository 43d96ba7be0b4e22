"""A griffe extension for the API pages: the docstrings' Sphinx roles as Markdown code.

rtloop's docstrings cross-reference with Sphinx roles (``:class:`Controller```); mkdocstrings
renders Markdown, where a role would show as ``:class:`` before the name. Each role becomes the
code span of its target (:func:`gen_parts.plain_roles`, which the generated pages use too).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import griffe

sys.path.insert(0, str(Path(__file__).resolve().parent))
from gen_parts import plain_roles  # noqa: E402


class SphinxRoles(griffe.Extension):
    """Rewrite the roles of every docstring griffe loads, before mkdocstrings parses it."""

    def on_instance(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = plain_roles(obj.docstring.value)
