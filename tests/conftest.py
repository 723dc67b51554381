"""Shared fixtures: the built-in config, and a helper that runs a coroutine in virtual time."""

from __future__ import annotations

from collections.abc import Callable, Coroutine
from typing import Any

import pytest

from octbot import config
from octbot.clock import run_virtual


@pytest.fixture
def cfg() -> config.Config:
    return config.load()


@pytest.fixture
def virtual() -> Callable[[Coroutine[Any, Any, Any]], Any]:
    return run_virtual
