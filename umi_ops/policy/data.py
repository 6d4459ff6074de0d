"""Training samples for the policy from a training dataset folder (UMI zarr replay buffer).

One sample per current step ``t`` of every selected episode (episode ``e`` spans steps
``[start, end)``): images and low-dim observation at ``t - (To-1)*s, ..., t``, actions at
``t, t + s, ..., t + (Ta-1)*s`` (``s`` = ``down_sample_steps``). Indices before the episode's
first step repeat the first step, indices past its last step repeat the last step. UMI's
``SequenceSampler`` clips low-dim observation indices the same way; for images it repeats
the oldest in-episode frame of the down-sampled window and for actions the last sampled step,
which is the same as here when ``s`` is 1. UMI's configs set ``action_padding`` False, which
skips the steps whose action horizon runs past the episode end; here padding is the default.

A sample (:meth:`PolicyDataset.__getitem__`), un-normalized, ready for the default collate::

    images  uint8   (n_cams, To, 3, H, W)   raw fisheye crops, camera order = ``camera_keys``
    lowdim  float32 (To, obs_dim)            :func:`umi_ops.policy.representation.obs_lowdim`
    action  float32 (Ta, action_dim)         :func:`umi_ops.policy.representation.actions_from_poses`

Low-dimensional arrays are read into memory once (they are small); image arrays are opened
lazily in each process that reads them (so DataLoader workers each open their own) and only
the ``To`` frames of a sample are decoded.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch.utils.data import Dataset

from umi_ops.datasets.zarr_export import read_replay_buffer
from umi_ops.policy.normalizer import Normalizer, RangeFitter
from umi_ops.policy.representation import (
    ActionRepr,
    LowdimLayout,
    actions_from_poses,
    check_repr,
    layout,
    obs_lowdim,
    pose_to_mat,
)

__all__ = ["PolicyDataConfig", "PolicyDataset", "dataset_stats_for_normalizer", "split_episodes"]


@dataclass(frozen=True)
class PolicyDataConfig:
    """What a sample holds. ``camera_keys`` None: every ``camera{i}_rgb`` of the dataset, in order."""

    obs_horizon: int = 2  # To: observation steps (images and low-dim)
    action_horizon: int = 16  # Ta: predicted action steps
    down_sample_steps: int = 1  # s: steps between consecutive observation/action steps (UMI: 3 at 60 Hz)
    action_repr: ActionRepr = "relative"
    camera_keys: tuple[str, ...] | None = None
    include_wrt_start: bool = True  # the rotation relative to the episode start in the observation
    action_padding: bool = True  # False: skip steps whose action horizon runs past the episode end

    def __post_init__(self) -> None:
        for name in ("obs_horizon", "action_horizon", "down_sample_steps"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} must be an int >= 1, got {v!r}")
        check_repr(self.action_repr)
        if self.camera_keys is not None and not all(isinstance(k, str) for k in self.camera_keys):
            raise ValueError(f"camera_keys must be a tuple of array names, got {self.camera_keys!r}")


def split_episodes(n_episodes: int, val_fraction: float, seed: int = 42) -> tuple[list[int], list[int]]:
    """Deterministic train/validation split of episode indices ``0..n_episodes-1`` (each list sorted).

    As UMI's ``get_val_mask``: with ``val_fraction > 0`` at least one validation episode and at least
    one training episode (when there are two or more), ``round(n * val_fraction)`` otherwise."""
    if n_episodes < 0:
        raise ValueError(f"n_episodes must be >= 0, got {n_episodes}")
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    n_val = 0 if val_fraction <= 0 else min(max(1, round(n_episodes * val_fraction)), n_episodes - 1)
    val_set: set[int] = set()
    if n_val > 0:
        val_set = {int(v) for v in np.random.default_rng(seed).choice(n_episodes, size=n_val, replace=False)}
    return [e for e in range(n_episodes) if e not in val_set], sorted(val_set)


def _zarr_path(root: Path) -> Path:
    root = Path(root)
    if root.suffix == ".zarr":
        return root
    p = root / "replay_buffer.zarr"
    if not p.exists():
        raise FileNotFoundError(f"{root}: no replay_buffer.zarr (build one with umi_ops.datasets.build_dataset)")
    return p


class PolicyDataset(Dataset[dict[str, torch.Tensor]]):
    """Samples of a training dataset (``root``: the dataset folder or its ``replay_buffer.zarr``).

    ``episodes``: the episode indices (order of ``meta/episode_ends``) to sample from, e.g. one side
    of :func:`split_episodes`; None: all. ``layout`` says where each feature sits in ``lowdim`` and
    ``action``. ``cache_bytes``: when the decoded frames of the selected episodes fit in this many bytes,
    they are decoded once (on first use, in each process) and kept in memory instead of being decoded
    again for every sample; 0 never caches."""

    def __init__(self, root: Path | str, config: PolicyDataConfig | None = None,
                 episodes: Sequence[int] | None = None, cache_bytes: int = 0) -> None:
        self.config = config or PolicyDataConfig()
        self.zarr_path = _zarr_path(Path(root))
        rb = read_replay_buffer(self.zarr_path)
        data: dict[str, Any] = rb["data"]
        self.episode_ends: NDArray[np.int64] = rb["meta"]["episode_ends"]
        self.attrs: dict[str, Any] = rb["attrs"]
        self.n_robots = sum(1 for k in data if k.startswith("robot") and k.endswith("_eef_pos"))
        if self.n_robots < 1 or any(f"robot{i}_eef_pos" not in data for i in range(self.n_robots)):
            raise ValueError(f"{self.zarr_path}: expected robot0_eef_pos .. robot{{n-1}}_eef_pos, got {sorted(data)}")
        self.fps = self._fps(Path(root))
        cams = self.config.camera_keys
        found = sorted((int(m.group(1)), k) for k in data if (m := re.fullmatch(r"camera(\d+)_rgb", k)))
        self.camera_keys: tuple[str, ...] = tuple(k for _, k in found) if cams is None else tuple(cams)
        missing = [k for k in self.camera_keys if k not in data]
        if missing:
            raise ValueError(f"{self.zarr_path}: no image array(s) {missing}; has {sorted(data)}")
        shapes = {tuple(data[k].shape[1:]) for k in self.camera_keys}
        if len(shapes) > 1:
            raise ValueError(f"cameras {self.camera_keys} differ in image shape: {sorted(shapes)}")
        self.image_hw: tuple[int, int] = tuple(shapes.pop()[:2]) if shapes else (0, 0)  # type: ignore[assignment]
        R = self.n_robots
        need = ["eef_pos", "eef_rot_axis_angle", "gripper_width", "demo_start_pose"]
        lacking = [f"robot{i}_{n}" for i in range(R) for n in need if f"robot{i}_{n}" not in data]
        if lacking:
            raise ValueError(f"{self.zarr_path}: lacks {lacking}")
        # (R, N, ...) float64, in memory
        self._pos = np.stack([np.asarray(data[f"robot{i}_eef_pos"][:], dtype=np.float64) for i in range(R)])
        self._rotvec = np.stack([np.asarray(data[f"robot{i}_eef_rot_axis_angle"][:], dtype=np.float64)
                                 for i in range(R)])
        self._width = np.stack([np.asarray(data[f"robot{i}_gripper_width"][:], dtype=np.float64)[:, 0]
                                for i in range(R)])
        self._start = np.stack([np.asarray(data[f"robot{i}_demo_start_pose"][:], dtype=np.float64)
                                for i in range(R)])
        n_eps = len(self.episode_ends)
        self.episodes: list[int] = list(range(n_eps)) if episodes is None else [int(e) for e in episodes]
        bad = [e for e in self.episodes if not 0 <= e < n_eps]
        if bad:
            raise ValueError(f"episode indices {bad} out of range: the dataset has {n_eps} episodes")
        self._indices = self._sample_indices()  # (n_samples, 3): current, episode start, episode end
        self.layout: LowdimLayout = layout(R, self.config.action_repr, self.config.include_wrt_start)
        self._images: dict[str, Any] | None = None
        self._images_pid: int | None = None
        self.cache_bytes = int(cache_bytes)
        self._cache: dict[str, NDArray[np.uint8]] | None = None  # camera key -> (n_cached, H, W, 3)
        self._cache_row: NDArray[np.int64] | None = None  # replay-buffer step -> cache row (-1: not cached)

    def _fps(self, root: Path) -> float | None:
        fps = self.attrs.get("umi_ops", {}).get("fps")
        info = root / "dataset_info.json"
        if fps is None and info.is_file():
            fps = json.loads(info.read_text()).get("fps")
        return float(fps) if fps is not None else None

    def _sample_indices(self) -> NDArray[np.int64]:
        cfg = self.config
        rows: list[NDArray[np.int64]] = []
        for e in self.episodes:
            start = 0 if e == 0 else int(self.episode_ends[e - 1])
            end = int(self.episode_ends[e])
            last = end if cfg.action_padding else end - (cfg.action_horizon - 1) * cfg.down_sample_steps
            cur = np.arange(start, max(last, start), dtype=np.int64)
            rows.append(np.stack([cur, np.full_like(cur, start), np.full_like(cur, end)], axis=1))
        return np.concatenate(rows) if rows else np.zeros((0, 3), dtype=np.int64)

    def __len__(self) -> int:
        return len(self._indices)

    @property
    def obs_dim(self) -> int:
        return self.layout.obs_dim

    @property
    def action_dim(self) -> int:
        return self.layout.action_dim

    @property
    def n_episodes(self) -> int:
        return len(self.episodes)

    def step_indices(self, idx: int | NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Replay-buffer step indices of sample(s) ``idx``: observation (..., To) and action (..., Ta)."""
        cfg = self.config
        cur, start, end = (np.asarray(self._indices[idx, k])[..., None] for k in range(3))
        s = cfg.down_sample_steps
        obs = cur + s * np.arange(-(cfg.obs_horizon - 1), 1, dtype=np.int64)
        act = cur + s * np.arange(cfg.action_horizon, dtype=np.int64)
        return np.clip(obs, start, end - 1), np.clip(act, start, end - 1)

    def lowdim_arrays(self, idx: int | NDArray[np.int64]) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Low-dim observation (..., To, obs_dim) and action (..., Ta, action_dim) of sample(s) ``idx``
        (an int or an index array), float32, without touching the images."""
        if isinstance(idx, (int, np.integer)) and not -len(self) <= int(idx) < len(self):
            raise IndexError(f"sample {idx} out of range for {len(self)} samples")
        obs_i, act_i = self.step_indices(idx)
        cur = obs_i[..., -1]  # (...,)
        ar = self.config.action_repr

        def poses(steps: NDArray[np.int64]) -> NDArray[np.float64]:  # (..., K) -> (..., R, K, 4, 4)
            return pose_to_mat(np.moveaxis(self._pos[:, steps], 0, -3), np.moveaxis(self._rotvec[:, steps], 0, -3))

        T_obs = poses(obs_i)
        w_obs = np.moveaxis(self._width[:, obs_i], 0, -2)  # (..., R, To)
        T_start = None
        if self.config.include_wrt_start:
            sp = np.moveaxis(self._start[:, cur], 0, -2)  # (..., R, 6)
            T_start = pose_to_mat(sp[..., :3], sp[..., 3:])
        lowdim = obs_lowdim(T_obs, w_obs, T_start, ar)
        action = actions_from_poses(poses(act_i), np.moveaxis(self._width[:, act_i], 0, -2), T_obs[..., -1, :, :], ar)
        return lowdim.astype(np.float32), action.astype(np.float32)

    def _image_arrays(self) -> dict[str, Any]:
        if self._images is None or self._images_pid != os.getpid():
            data = read_replay_buffer(self.zarr_path)["data"]
            self._images = {k: data[k] for k in self.camera_keys}
            self._images_pid = os.getpid()
        return self._images

    def _episode_ranges(self) -> list[tuple[int, int]]:
        return [(0 if e == 0 else int(self.episode_ends[e - 1]), int(self.episode_ends[e])) for e in self.episodes]

    def cached_bytes_needed(self) -> int:
        """Bytes the decoded frames of the selected episodes take (what ``cache_bytes`` is compared with)."""
        H, W = self.image_hw
        n = sum(b - a for a, b in self._episode_ranges())
        return n * H * W * 3 * len(self.camera_keys)

    def _image_cache(self) -> tuple[dict[str, NDArray[np.uint8]], NDArray[np.int64]] | None:
        if self.cache_bytes <= 0 or self.cached_bytes_needed() > self.cache_bytes:
            return None
        if self._cache is None or self._cache_row is None or self._images_pid != os.getpid():
            arrays = self._image_arrays()
            ranges = self._episode_ranges()
            row = np.full(int(self.episode_ends[-1]) if len(self.episode_ends) else 0, -1, dtype=np.int64)
            k = 0
            for a, b in ranges:
                row[a:b] = np.arange(k, k + b - a)
                k += b - a
            self._cache = {key: np.concatenate([np.asarray(arrays[key][a:b]) for a, b in ranges])
                           if ranges else np.zeros((0, *self.image_hw, 3), np.uint8) for key in self.camera_keys}
            self._cache_row = row
        return self._cache, self._cache_row

    def images(self, idx: int) -> NDArray[np.uint8]:
        """Images of sample ``idx``: (n_cams, To, 3, H, W) uint8; decodes only the frames it needs (or reads
        them from the in-memory cache, see ``cache_bytes``)."""
        obs_i, _ = self.step_indices(idx)
        cached = self._image_cache()
        if cached is not None:
            cache, row = cached
            return np.stack([cache[key][row[obs_i]].transpose(0, 3, 1, 2) for key in self.camera_keys])
        arrays = self._image_arrays()
        H, W = self.image_hw
        out = np.empty((len(self.camera_keys), len(obs_i), 3, H, W), dtype=np.uint8)
        for c, key in enumerate(self.camera_keys):
            frames = {int(i): np.asarray(arrays[key][int(i)]) for i in np.unique(obs_i)}
            for k, i in enumerate(obs_i):
                out[c, k] = frames[int(i)].transpose(2, 0, 1)
        return out

    def __getitem__(self, idx: int) -> dict[str, torch.Tensor]:
        idx = int(idx)
        if not -len(self) <= idx < len(self):
            raise IndexError(f"sample {idx} out of range for {len(self)} samples")
        idx %= len(self)
        lowdim, action = self.lowdim_arrays(idx)
        return {"images": torch.from_numpy(self.images(idx)), "lowdim": torch.from_numpy(lowdim),
                "action": torch.from_numpy(action)}

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_images"] = None  # zarr handles are reopened in each process
        state["_images_pid"] = None
        state["_cache"] = None  # and the cache is decoded again there
        state["_cache_row"] = None
        return state

    def iter_lowdim(self, batch_size: int = 4096) -> Iterator[dict[str, NDArray[np.float32]]]:
        """Every sample's ``lowdim`` and ``action`` in batches, in sample order, without images."""
        for a in range(0, len(self), batch_size):
            lowdim, action = self.lowdim_arrays(np.arange(a, min(a + batch_size, len(self))))
            yield {"lowdim": lowdim, "action": action}


def dataset_stats_for_normalizer(dataset: PolicyDataset, batch_size: int = 4096,
                                 range_eps: float = 1e-4) -> Normalizer:
    """Fit a :class:`Normalizer` on every sample of ``dataset`` (one streaming pass over the low-dim
    data; no image is decoded): positions and widths to [-1, 1], 6D rotations unchanged."""
    if len(dataset) == 0:
        raise ValueError("cannot fit a normalizer on an empty dataset (no samples in the selected episodes)")
    fitter = RangeFitter(dataset.layout, range_eps)
    for batch in dataset.iter_lowdim(batch_size):
        fitter.update(batch)
    return fitter.normalizer()
