"""Command-line option types with bounds, for every command's numbers and endpoints: a value
out of them is argparse's usage error (exit 2, naming the option), never a traceback or a
socket error further on."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def number(kind: type[int] | type[float], low: float, high: float) -> Callable[[str], float]:
    """An option's type: a finite ``kind`` (int or float) in ``[low, high]``."""

    def parse(text: str) -> float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a{'n integer' if kind is int else ' number'}"
                                             f": {text!r}") from None
        if not (math.isfinite(value) and low <= value <= high):
            raise argparse.ArgumentTypeError(f"must be within [{low:g}, {high:g}] (got {text})")
        return value

    return parse


def endpoint(text: str) -> str:
    """An endpoint option's type: ``tcp://HOST:PORT`` or ``ipc://PATH``, as in the config."""
    if not text.startswith(("tcp://", "ipc://")) or len(text) > 4096:
        raise argparse.ArgumentTypeError(f"must be tcp://HOST:PORT or ipc://PATH (got {text!r})")
    return text
