"""Shared fixtures."""

from __future__ import annotations

import itertools

import pytest
from runs import run_cli


@pytest.fixture
def run_config(tmp_path):
    """``run_config("step.toml", 'plant.kind="arm"', ...)`` -> runs.Run, in lockstep."""
    counter = itertools.count()

    def _run(config: str, *overrides: str):
        return run_cli(config, tmp_path, *overrides, name=f"run{next(counter)}")

    return _run
