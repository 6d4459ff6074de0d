"""Policy tests run torch on one intra-op thread: tiny CPU models run faster so, and far faster on a
shared, busy machine (two threads made a tiny U-Net call up to 200x slower here)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
