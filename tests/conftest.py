"""Test configuration: the fixture plugins (tests/fixtures/), the shared/ data folder, the fast lane's markers."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "osmesa")

pytest_plugins = ["tests.fixtures.sessions"]

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


@pytest.fixture
def torch_one_thread() -> Iterator[None]:
    """torch on one intra-op thread for the test: tiny CPU models run faster so, and far faster on a shared,
    busy machine (two threads made a tiny U-Net call up to 200x slower here)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"{SHARED} is absent")
    return SHARED


# The fast lane (`make test-fast`): what renders a virtual session or runs the pipeline end to end is marked here,
# from the fixtures a test uses and the module it is in, so no test has to remember to mark itself.
RENDERING_FIXTURES = frozenset({"tiny_session", "tiny_bimanual", "slam_session", "fault_session", "marker_session"})
RENDERING_MODULES = frozenset({"test_render.py", "test_synth.py", "test_synth_cli.py", "test_synth_unusable.py",
                               "test_synth_dynamic_toss.py"})
E2E_MODULES = frozenset({"test_scene_runs.py", "test_faults.py", "test_hostile_scenes.py", "test_closed_loop.py",
                         "test_ddp.py", "test_franky.py", "test_workspace_loads_with_the_dagster_cli"})


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        module = item.path.name
        if RENDERING_FIXTURES & set(getattr(item, "fixturenames", ())) or module in RENDERING_MODULES:
            item.add_marker(pytest.mark.render)
        if module in E2E_MODULES or item.name in E2E_MODULES:
            item.add_marker(pytest.mark.e2e)
