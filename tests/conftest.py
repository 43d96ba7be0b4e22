"""Shared fixtures."""

from __future__ import annotations

import contextlib
import itertools
import uuid

import pytest
from runs import run_cli

from rtloop.wire import shm


@pytest.fixture
def run_config(tmp_path):
    """``run_config("step.toml", 'plant.kind="arm"', ...)`` -> runs.Run, in lockstep."""
    counter = itertools.count()

    def _run(config: str, *overrides: str):
        return run_cli(config, tmp_path, *overrides, name=f"run{next(counter)}")

    return _run


@pytest.fixture
def shm_name():
    """A fresh ``shm://`` link name; its file is removed after the test."""
    name = f"test-{uuid.uuid4().hex[:12]}"
    yield name
    with contextlib.suppress(OSError):
        shm.path_of(name).unlink()
