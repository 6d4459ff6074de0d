"""Shared fixtures: tiny virtual sessions rendered once per test run, the shared/ data folder."""

from __future__ import annotations

import os
from collections.abc import Iterator
from fractions import Fraction
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "osmesa")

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


def tiny_config(root: Path, **kw: object):
    from umi_ops.sim.session import SynthConfig

    base: dict[str, object] = {
        "task": "cup_arrangement", "scene": "tiny", "demos": 1, "seed": 3, "grippers": 1, "data_root": root,
        "width": 160, "height": 120, "fps": Fraction(30000, 1001), "mapping_s": 4.0, "calibration_cycles": 5, "workers": 1,
    }
    base.update(kw)
    return SynthConfig(**base)  # type: ignore[arg-type]


@pytest.fixture(scope="session")
def make_tiny_config():
    """``make_tiny_config(root, **overrides)`` -> a tiny SynthConfig."""
    return tiny_config


@pytest.fixture(scope="session")
def tiny_session(tmp_path_factory: pytest.TempPathFactory):
    """A 1-gripper session at 160x120: mapping, calibration and one demo (rendered once)."""
    from umi_ops.sim.session import synthesize

    root = tmp_path_factory.mktemp("umi_data")
    return synthesize(tiny_config(root))


@pytest.fixture(scope="session")
def tiny_bimanual(tmp_path_factory: pytest.TempPathFactory):
    """A 2-gripper box_lift session at 160x120 with one demo, rendered with 2 worker processes."""
    from umi_ops.sim.session import synthesize

    root = tmp_path_factory.mktemp("umi_data_bi")
    return synthesize(tiny_config(root, task="box_lift", scene="tiny_bi", grippers=2, workers=2, mapping_s=3.0))


@pytest.fixture(scope="session")
def slam_session(tmp_path_factory: pytest.TempPathFactory):
    """A 1-gripper session at 320x240 (the smallest the SLAM stage maps reliably): 6 s mapping, one demo."""
    from umi_ops.sim.session import synthesize

    root = tmp_path_factory.mktemp("umi_data_slam")
    return synthesize(tiny_config(root, scene="slam", width=320, height=240, mapping_s=6.0, workers=2))


@pytest.fixture(scope="session")
def fault_session(tmp_path_factory: pytest.TempPathFactory):
    """A 1-gripper session at 320x240 with planted faults: demo 0 is normal, demo 1 ends with a reach
    past any robot's workspace, demo 2 has a 2.5 s unusable (blank) stretch in the middle."""
    from umi_ops.sim.session import synthesize

    root = tmp_path_factory.mktemp("umi_data_faults")
    return synthesize(tiny_config(root, scene="faults", width=320, height=240, mapping_s=6.0, workers=2, demos=3,
                                  reach_out_demos=(1,), unusable_s=2.5, unusable_demos=(2,)))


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
