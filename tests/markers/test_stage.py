"""The scene-level marker stage: detections of every video, calibration, widths, and the fallback."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from umi_ops.ingest.registry import scan_raw_videos
from umi_ops.ingest.videos import ingest_scene
from umi_ops.markers.stage import calibrate_scene, detect_scene


@pytest.fixture(scope="module")
def staged(marker_session):
    res = ingest_scene(marker_session.scene_dir, scan_raw_videos(marker_session.scene_dir))
    dets = detect_scene(marker_session.scene_dir, res.videos, workers=2)
    return res, dets


def test_scene_calibration_and_demo_widths(marker_session, staged) -> None:
    res, dets = staged
    assert set(dets.column("video_id").to_pylist()) == set(res.videos.column("video_id").to_pylist())
    out = calibrate_scene("markers", res.videos, dets, res.frames)
    cal = out["gripper_calibrations"].to_pylist()
    assert len(cal) == 1 and cal[0]["status"] == "ok" and cal[0]["gripper_id"] == 0
    assert cal[0]["max_width"] == pytest.approx(0.08, abs=0.003)
    w = out["widths"]
    demo = next(r for r in res.videos.to_pylist() if r["role"] == "demo")
    assert w.num_rows == demo["n_frames"]
    gt = pq.read_table(marker_session.gt_path("demo"))
    measured = pc.equal(w["width_state"], "measured").to_numpy(zero_copy_only=False)
    err = np.abs(w["gripper_width"].to_numpy(zero_copy_only=False)[measured] -
                 gt["gripper_width"].to_numpy()[measured])
    assert measured.mean() > 0.9 and err.mean() < 0.0015


def test_no_calibration_video_falls_back_to_an_earlier_scene(staged) -> None:
    res, dets = staged
    first = calibrate_scene("markers", res.videos, dets, res.frames)["gripper_calibrations"]
    no_calib = res.videos.filter(pc.not_equal(res.videos["role"], "gripper_calibration"))
    alone = calibrate_scene("later", no_calib, dets, res.frames)
    row = alone["gripper_calibrations"].to_pylist()[0]
    assert row["status"] == "error" and "no gripper calibration video" in row["reason"]
    assert set(alone["widths"].column("width_state").to_pylist()) == {"unknown"}  # never invented
    helped = calibrate_scene("later", no_calib, dets, res.frames, earlier=first)
    row = helped["gripper_calibrations"].to_pylist()[0]
    assert row["status"] == "ok" and "using the calibration of scene markers" in row["reason"]
    assert row["scene"] == "later"
    assert "measured" in set(helped["widths"].column("width_state").to_pylist())
    assert isinstance(helped["widths"], pa.Table)
