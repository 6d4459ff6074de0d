"""Policy tests run torch on one intra-op thread (see ``torch_one_thread`` in tests/conftest.py)."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True)
def one_thread(torch_one_thread: None) -> None:
    """Every test here gets :func:`torch_one_thread`."""
