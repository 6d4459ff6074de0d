"""The scene picture: a PNG with sample frames and the width plot."""

from __future__ import annotations

from pathlib import Path

import cv2
import pyarrow as pa
import pyarrow.parquet as pq

from umi_ops.markers.pictures import sample_frames, scene_picture
from umi_ops.markers.width import calibrate_gripper, widths_for_video


def test_scene_picture(tmp_path: Path, marker_session) -> None:
    s = marker_session
    samples = sample_frames(s.video_path("demo"), s.detections["demo"], n=3)
    assert len(samples) in (1, 2, 3) and all(rows.num_rows >= 2 for _, _, rows in samples)
    truth = pq.read_table(s.gt_path("demo"))
    frames = pa.table({"video_id": ["markers/demo"] * truth.num_rows, "frame_idx": truth.column("frame_idx"),
                       "t_ns": truth.column("t_ns")})
    calib = calibrate_gripper(s.detections["gripper_calibration"], (0, 1), None)
    widths = widths_for_video(s.detections["demo"], frames, calib)
    out = scene_picture(tmp_path / "pictures" / "markers.png", samples, [widths], title="markers")
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] >= 400 and img.shape[1] >= 600
    assert sample_frames(s.video_path("demo"), s.detections["demo"].slice(0, 0)) == []
