"""Configuration and result of a training dataset build."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

__all__ = ["DatasetConfig", "DatasetInfo"]

ZarrImageCodec = Literal["jpeg", "blosc", "none"]
VideoCodec = Literal["h264", "hevc", "libsvtav1"]


@dataclass(frozen=True)
class DatasetConfig:
    """How :func:`umi_ops.datasets.build_dataset` turns episodes into training data.

    Images are ``image_width`` x ``image_height`` crops of the raw fisheye frames (no
    undistortion); ``mirror_swap`` applies UMI's mirror swap with ``mirror_polygons`` (two
    polygons, left then right, in UMI's canonical coordinates, see
    :mod:`umi_ops.datasets.images`; ``None``: UMI's HERO9 mirrors). ``fps`` is the step rate
    (``None``: measured from the steps' ``t_ns``; LeRobot needs a whole number).
    """

    image_width: int = 224
    image_height: int = 224
    mirror_swap: bool = False
    mirror_polygons: tuple[tuple[tuple[float, float], ...], tuple[tuple[float, float], ...]] | None = None
    export_zarr: bool = True
    export_zarr_zip: bool = True  # also replay_buffer.zarr.zip, what UMI's UmiDataset opens (with export_zarr)
    export_lerobot: bool = True
    fps: int | None = None
    task: str = "demonstration"
    robot_type: str | None = "umi_gripper"
    # The virtual room (``ground_truth/session.json`` seed) the demonstrations were recorded in, so a simulated
    # deployment happens there (None: real or mixed scenes). Recorded in dataset_info.json for deploy.
    scene_seed: int | None = None
    # UMI zarr replay buffer
    zarr_image_codec: ZarrImageCodec = "jpeg"
    jpeg_quality: int = 95
    zarr_lowdim_chunk: int = 16384  # rows per chunk of the low-dimensional arrays
    # LeRobot v3 videos (LeRobot's own defaults: libsvtav1, crf 30, g 2, yuv420p)
    video_codec: VideoCodec = "h264"
    video_crf: int = 23
    video_gop: int = 2
    video_preset: str = "fast"
    chunks_size: int = 1000
    data_files_size_in_mb: int = 100
    video_files_size_in_mb: int = 200
    # Streaming
    write_batch: int = 32  # frames per camera held before they are written
    max_open_videos: int = 4

    def __post_init__(self) -> None:
        for name in ("image_width", "image_height", "chunks_size", "data_files_size_in_mb",
                     "video_files_size_in_mb", "write_batch", "max_open_videos", "zarr_lowdim_chunk"):
            v = getattr(self, name)
            if not isinstance(v, int) or v <= 0:
                raise ValueError(f"{name} must be an int > 0, got {v!r}")
        if self.export_lerobot and (self.image_width % 2 or self.image_height % 2):
            raise ValueError(f"LeRobot videos (yuv420p) need an even image size, got "
                             f"{self.image_width}x{self.image_height}")
        if self.fps is not None and (not isinstance(self.fps, int) or self.fps <= 0):
            raise ValueError(f"fps must be a whole number > 0 or None, got {self.fps!r}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, got {self.jpeg_quality}")
        if self.zarr_image_codec not in ("jpeg", "blosc", "none"):
            raise ValueError(f"zarr_image_codec must be 'jpeg', 'blosc' or 'none', got {self.zarr_image_codec!r}")
        if self.video_codec not in ("h264", "hevc", "libsvtav1"):
            raise ValueError(f"video_codec must be 'h264', 'hevc' or 'libsvtav1', got {self.video_codec!r}")
        if not 0 <= self.video_crf <= 63:
            raise ValueError(f"video_crf must be in 0..63, got {self.video_crf}")
        if self.video_gop <= 0:
            raise ValueError(f"video_gop must be > 0, got {self.video_gop}")
        if not (self.export_zarr or self.export_lerobot):
            raise ValueError("nothing to build: export_zarr and export_lerobot are both off")
        if not self.task.strip():
            raise ValueError("task must be a non-empty description")
        polys = self.mirror_polygons
        if polys is not None and (len(polys) != 2 or any(len(p) < 3 for p in polys)):
            raise ValueError(f"mirror_polygons must be two polygons (left, right) of >= 3 (x, y) vertices, got {polys!r}")


@dataclass
class DatasetInfo:
    """What a build wrote (``dataset_info.json``). ``features``: per UMI stream name (``robot0_eef_pos``,
    ``camera0_rgb``, ...) its ``dtype`` and per-step ``shape``; ``paths``: ``root``, ``zarr``, ``lerobot``,
    ``stats``, ``episodes`` (those written). With ``fps``, ``config.scene_seed`` and ``source_video_size`` it holds
    everything a deployment needs to know of the data (``deploy.learned``)."""

    n_episodes: int
    n_frames: int
    fps: int
    n_robots: int
    image_size: tuple[int, int]  # (height, width)
    features: dict[str, dict[str, Any]]
    paths: dict[str, Path]
    config: DatasetConfig
    seconds: float = 0.0
    episode_ids: list[str] = field(default_factory=list)
    #: (width, height) of the demo videos the images were cropped from (None: they differ); what a deployed
    #: policy's wrist camera must deliver
    source_video_size: tuple[int, int] | None = None

    def to_json(self) -> str:
        d = asdict(self)
        d["paths"] = {k: str(v) for k, v in self.paths.items()}
        return json.dumps(d, indent=2, default=str)
