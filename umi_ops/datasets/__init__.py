"""Training datasets: selected episodes -> UMI zarr replay buffer and LeRobot v3.0 exports.

:func:`build_dataset` is the entry point; :func:`read_replay_buffer` and :func:`read_lerobot`
open what it wrote. See :mod:`umi_ops.datasets.build` for the output layout.
"""

from umi_ops.datasets.build import build_dataset
from umi_ops.datasets.config import DatasetConfig, DatasetInfo
from umi_ops.datasets.frames import VideoFrames, VideoReadError
from umi_ops.datasets.images import CropResize, canonical_mirror_polygons, mirror_masks, mirror_swap
from umi_ops.datasets.lerobot_export import LeRobotData, read_lerobot
from umi_ops.datasets.zarr_export import read_replay_buffer

__all__ = [
    "CropResize",
    "DatasetConfig",
    "DatasetInfo",
    "LeRobotData",
    "VideoFrames",
    "VideoReadError",
    "build_dataset",
    "canonical_mirror_polygons",
    "mirror_masks",
    "mirror_swap",
    "read_lerobot",
    "read_replay_buffer",
]
