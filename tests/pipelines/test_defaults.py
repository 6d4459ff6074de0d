"""One default per setting: the layers above the library (Dagster asset configs, the ``umi`` commands) either take
a setting's default from the library's dataclass or leave it unset (None: the layer below decides); where one
still spells a default out, it must be the library's. The gripper's physical constants live in umi_ops.config."""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Callable
from fractions import Fraction
from typing import Any

import pytest
import typer.models

from deploy.cli import deploy_command, replay_command
from deploy.controller import SafetyConfig
from deploy.evaluation import RolloutConfig
from deploy.franky_backend import FrankyArmConfig
from deploy.sim_arm import SimArmConfig
from pipelines import cli as pipelines_cli
from pipelines.assets.dataset import DatasetConfig as DatasetAssetConfig
from pipelines.assets.episodes import EpisodesConfig
from pipelines.assets.evaluation import EvaluationConfig
from pipelines.assets.training import TrainingConfig
from umi_ops.config import GripperGeometry
from umi_ops.datasets.config import DatasetConfig
from umi_ops.episodes.cut import EpisodeConfig
from umi_ops.episodes.stage import FilterConfig
from umi_ops.kinematics.feasibility import FeasibilityConfig
from umi_ops.kinematics.robots import UmiGripperModel
from umi_ops.policy.cli import train_command
from umi_ops.policy.config import TrainConfig
from umi_ops.sim.cli import main as synth
from umi_ops.sim.session import SynthConfig


def _library_defaults(*classes: type, rename: dict[str, str] | None = None) -> dict[str, Any]:
    """Field name -> default of the library dataclasses (earlier classes win), under the layer's names."""
    out: dict[str, Any] = {}
    for cls in reversed(classes):
        for f in dataclasses.fields(cls):
            if f.default is not dataclasses.MISSING:
                out[f.name] = f.default
            elif f.default_factory is not dataclasses.MISSING:
                out[f.name] = f.default_factory()
    for layer_name, lib_name in (rename or {}).items():
        out[layer_name] = out[lib_name]
    return out


def _config_defaults(cls: type) -> dict[str, Any]:
    """A Dagster Config's defaults as a run without config gets them (factories included; None: not given)."""
    return {k: v for k, v in cls().model_dump().items() if v is not None}


def _command_defaults(command: Callable[..., Any]) -> dict[str, Any]:
    """A typer command's spelled-out defaults (None, "not given", is left out: the layer below decides)."""
    out = {}
    for name, p in inspect.signature(command).parameters.items():
        d = p.default.default if isinstance(p.default, typer.models.OptionInfo) else p.default
        if d is not inspect.Parameter.empty and d is not None and d is not ...:
            out[name] = d
    return out


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, tuple | list) and isinstance(b, tuple | list):
        return list(a) == list(b)
    if a == "" and b == ():  # a list option given as text: empty
        return True
    if isinstance(b, Fraction) and isinstance(a, str):
        return Fraction(a) == b
    return bool(a == b)


LAYERS: list[tuple[str, Callable[[], dict[str, Any]], Callable[[], dict[str, Any]], int]] = [
    # (layer, its defaults, the library's, the least number of settings they must share)
    ("filtered_episodes config", lambda: _config_defaults(EpisodesConfig),
     lambda: _library_defaults(EpisodeConfig, FilterConfig, FeasibilityConfig), 5),
    ("trained_checkpoint config", lambda: _config_defaults(TrainingConfig), lambda: _library_defaults(TrainConfig), 6),
    ("umi train", lambda: _command_defaults(train_command), lambda: _library_defaults(TrainConfig), 14),
    ("training_dataset config", lambda: _config_defaults(DatasetAssetConfig),
     lambda: _library_defaults(DatasetConfig, rename={"image_size": "image_width"}), 2),
    ("umi dataset", lambda: _command_defaults(pipelines_cli.dataset), lambda: _config_defaults(DatasetAssetConfig), 2),
    ("policy_evaluation config", lambda: _config_defaults(EvaluationConfig),
     lambda: {**_library_defaults(RolloutConfig), "robots": list(FilterConfig().robots)}, 4),
    ("umi evaluate", lambda: _command_defaults(pipelines_cli.evaluate), lambda: _config_defaults(EvaluationConfig), 1),
    ("umi deploy", lambda: _command_defaults(deploy_command), lambda: _library_defaults(RolloutConfig), 5),
    ("umi replay", lambda: _command_defaults(replay_command), lambda: _library_defaults(RolloutConfig), 1),
    ("umi synth", lambda: _command_defaults(synth), lambda: _library_defaults(SynthConfig), 11),
]


@pytest.mark.parametrize(("layer", "ours", "library", "least"), LAYERS, ids=[x[0] for x in LAYERS])
def test_a_layer_spells_no_default_other_than_the_library(layer: str, ours: Callable[[], dict[str, Any]],
                                                          library: Callable[[], dict[str, Any]], least: int) -> None:
    mine, theirs = ours(), library()
    shared = sorted(set(mine) & set(theirs))
    assert len(shared) >= least, f"{layer}: only {shared} compared; has a setting been renamed?"
    differ = {k: (mine[k], theirs[k]) for k in shared if not _same(mine[k], theirs[k])}
    assert not differ, f"{layer}: defaults that disagree with the layer below (ours, theirs): {differ}"


def test_the_gripper_stroke_and_camera_offset_come_from_umi_ops_config() -> None:
    g = GripperGeometry()
    assert SafetyConfig().max_width == SimArmConfig().gripper_max_width == FrankyArmConfig().gripper_max_width \
        == UmiGripperModel().finger_opening == g.max_width
    assert UmiGripperModel().cam_tcp_translation == g.cam_tcp_translation
