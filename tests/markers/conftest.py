"""A small virtual session at 480x360 (finger tags large enough for cv2), rendered once, and its detections."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pytest

from umi_ops.camera.fisheye import FisheyeIntrinsics
from umi_ops.config import TagConfig


@dataclass(frozen=True)
class MarkerSession:
    scene_dir: Path
    intr: FisheyeIntrinsics
    videos: dict[str, dict]  # role -> the session.json entry of that video (one per role)
    detections: dict[str, pa.Table]  # role -> TAG_DETECTIONS_SCHEMA table

    def video_path(self, role: str) -> Path:
        return self.scene_dir / "raw_videos" / self.videos[role]["file_name"]

    def gt_path(self, role: str) -> Path:
        return self.scene_dir / "ground_truth" / f"{Path(self.videos[role]['file_name']).stem}.parquet"


@pytest.fixture(scope="session")
def marker_session(tmp_path_factory: pytest.TempPathFactory, make_tiny_config) -> MarkerSession:
    from umi_ops.markers.detect import detect_video
    from umi_ops.sim.session import synthesize

    root = tmp_path_factory.mktemp("umi_data_markers")
    cfg = make_tiny_config(root, scene="markers", width=480, height=360, mapping_s=2.0, workers=2)
    summary = synthesize(cfg)
    meta = json.loads((summary.scene_dir / "ground_truth" / "session.json").read_text())
    videos = {v["role"]: v for v in meta["videos"]}
    intr = FisheyeIntrinsics.load(summary.scene_dir / "camera_intrinsics.json")
    dets = {
        role: detect_video(summary.scene_dir / "raw_videos" / v["file_name"], intr, TagConfig(),
                           video_id=f"markers/{Path(v['file_name']).stem}")
        for role, v in videos.items()
    }
    return MarkerSession(scene_dir=summary.scene_dir, intr=intr, videos=videos, detections=dets)
