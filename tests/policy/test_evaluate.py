"""The demonstrations' own spread: the error of the best constant guess, the yardstick for a policy."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from tests.policy.test_data import write_dataset
from umi_ops.policy.data import PolicyDataConfig, PolicyDataset
from umi_ops.policy.evaluate import mean_action_chunk
from umi_ops.policy.representation import action_errors


def test_mean_chunk_is_a_valid_relative_action_and_beats_other_constants(tmp_path: Path) -> None:
    write_dataset(tmp_path, 1, lengths=(30, 25, 28), seed=3)
    cfg = PolicyDataConfig(obs_horizon=2, action_horizon=4)
    train, val = PolicyDataset(tmp_path, cfg, episodes=[0, 1]), PolicyDataset(tmp_path, cfg, episodes=[2])
    mean = mean_action_chunk(train)
    assert mean.shape == (4, 10)
    assert np.allclose(mean[0, :9], [0, 0, 0, 1, 0, 0, 0, 1, 0], atol=1e-6)  # relative: step 0 is the identity
    targets = torch.from_numpy(np.concatenate([b["action"] for b in val.iter_lowdim()]).astype(np.float64))
    spread = {k: float(v) for k, v in action_errors(torch.from_numpy(mean).expand_as(targets), targets, 1).items()}
    assert spread["pos_mm"] > 0.5 and spread["width_mm"] > 1.0
    # A worse constant (shifted by 1 cm) scores worse than the mean.
    worse = torch.from_numpy(mean.copy())
    worse[:, :3] += 0.01
    assert float(action_errors(worse.expand_as(targets), targets, 1)["pos_mm"]) > spread["pos_mm"]
