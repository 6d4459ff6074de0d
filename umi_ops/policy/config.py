"""Training settings (:class:`TrainConfig`), importable without torch: the CLI and the Dagster asset take their
defaults from here, so each default is declared once."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

__all__ = ["TrainConfig"]


@dataclass
class TrainConfig:
    """Training settings; defaults follow UMI's Diffusion Policy config where it has one.

    ``down_sample_steps`` None: ``round(dataset fps / policy_hz)`` (UMI: 60 Hz video, 3 steps, 20 Hz).
    ``policy_overrides``: :class:`~umi_ops.policy.model.PolicyConfig` fields over the preset's
    (e.g. ``{"unet_channels": (32, 64)}``, ``{"encoder": "clip_vit_b16", "encoder_weights": PATH}``).
    """

    preset: str = "small"
    max_steps: int = 2000
    batch_size: int = 64
    lr: float = 3e-4
    betas: tuple[float, float] = (0.95, 0.999)
    eps: float = 1e-8
    weight_decay: float = 1e-6
    lr_schedule: str = "cosine"  # any diffusers.optimization scheduler name
    warmup_steps: int = 500
    ema: bool = True
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    val_fraction: float = 0.1  # of the episodes, held out
    val_every: int = 500
    val_batches: int = 8
    checkpoint_every: int = 500
    log_every: int = 10
    seed: int = 42
    num_workers: int = 0
    train_episodes_limit: int | None = None  # train on the first N episodes of the split only (learning curves)
    snapshot_every: int = 0  # also keep the checkpoint of every N-th step in snapshots/step_<N>/ (0: none)
    image_cache_gib: float = 2.0  # decoded images kept in memory when the split fits (0: decode every sample)
    mixed_precision: bool = True  # bf16 autocast, CUDA only
    device: str | None = None  # None: cuda (cuda:LOCAL_RANK under torchrun) when available, else cpu
    action_repr: str = "relative"
    obs_horizon: int = 2
    action_horizon: int = 16
    n_action_steps: int = 8
    down_sample_steps: int | None = None
    policy_hz: float = 20.0
    policy_overrides: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from umi_ops.policy.model import PRESETS, PolicyConfig  # torch: only when a config is made
        from umi_ops.policy.representation import check_repr

        self.betas = (float(self.betas[0]), float(self.betas[1]))
        if self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {self.preset!r}")
        check_repr(self.action_repr)
        for name in ("max_steps", "batch_size", "val_every", "val_batches", "checkpoint_every", "log_every",
                     "obs_horizon", "action_horizon", "n_action_steps"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} must be an int >= 1, got {v!r}")
        for name in ("warmup_steps", "num_workers", "snapshot_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 0:
                raise ValueError(f"{name} must be an int >= 0, got {v!r}")
        if self.train_episodes_limit is not None and self.train_episodes_limit < 1:
            raise ValueError(f"train_episodes_limit must be >= 1 or None, got {self.train_episodes_limit}")
        if not self.image_cache_gib >= 0:
            raise ValueError(f"image_cache_gib must be >= 0, got {self.image_cache_gib}")
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.down_sample_steps is not None and self.down_sample_steps < 1:
            raise ValueError(f"down_sample_steps must be >= 1 or None, got {self.down_sample_steps}")
        if self.policy_hz <= 0:
            raise ValueError(f"policy_hz must be > 0, got {self.policy_hz}")
        known = {f.name for f in dataclasses.fields(PolicyConfig)}
        fixed = {"action_dim", "lowdim_dim", "n_cameras", "n_robots", "action_repr", "obs_horizon",
                 "action_horizon", "n_action_steps", "image_size"}
        bad = sorted(set(self.policy_overrides) - (known - fixed))
        if bad:
            raise ValueError(
                f"policy_overrides has field(s) {bad} that are not PolicyConfig fields or come from the dataset "
                f"and this config; allowed: {sorted(known - fixed)}"
            )

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["betas"] = list(self.betas)
        d["policy_overrides"] = json.loads(json.dumps(self.policy_overrides))
        return d
