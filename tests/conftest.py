"""Fixtures shared by the test modules."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from tests.runtime_support import Processes


@pytest.fixture
def procs() -> Iterator[Processes]:
    """The processes a test starts, all stopped when it ends (also when it fails)."""
    with Processes() as p:
        yield p
