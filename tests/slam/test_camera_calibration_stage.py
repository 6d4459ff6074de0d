"""The scene's own camera calibration (``<scene>/calibration/``) feeding the SLAM stage."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from umi_ops.camera.fisheye import UMI_HERO9_2_7K
from umi_ops.slam.stage import calibrate_scene_camera, calibrated_camera, load_imu_alignment


@pytest.mark.render
def test_scene_calibration_folder(tmp_path: Path) -> None:
    from umi_ops.sim.calibration_video import CalibrationVideoConfig, record_calibration_video

    scene = tmp_path / "scene"
    assert calibrate_scene_camera("s", scene, tmp_path / "out0").to_pylist()[0]["status"] == "none"
    folder = scene / "calibration"
    folder.mkdir(parents=True)
    (folder / "board.yaml").write_text("board: charuco\nsquares: 3x3\nsquare_size: 0.03\nmarker_size: 0.022\n")
    cfg = CalibrationVideoConfig(width=640, height=480, duration_s=5.0, seed=2)
    record_calibration_video(folder / "GX010001.MP4", cfg)
    bad = calibrate_scene_camera("s", scene, tmp_path / "out1").to_pylist()[0]  # wrong board: refused, with why
    assert bad["status"] == "failed" and "calibration" in bad["reason"]
    b = cfg.board
    (folder / "board.yaml").write_text(
        f"board: charuco\nsquares: {b.cols}x{b.rows}\nsquare_size: {b.square_size}\nmarker_size: {b.marker_size}\n"
        f"dictionary: {b.dictionary}\n")
    row = calibrate_scene_camera("s", scene, tmp_path / "out2").to_pylist()[0]
    assert row["status"] == "ok", row["reason"]
    truth = UMI_HERO9_2_7K.scaled(640, 480)
    assert abs(row["fx"] / truth.fx - 1) < 0.01 and abs(row["cx"] - truth.cx) < 2
    intr, out = calibrated_camera(calibrate_scene_camera("s", scene, tmp_path / "out2"))
    assert intr is not None and out is not None and np.isclose(intr.fx, row["fx"])
    got = load_imu_alignment(out)  # the GoPro video's IMU rotation, for the SLAM stage
    assert got is not None and row["imu_alignment"]
    R_fix, offset_ns, _ = got
    assert np.degrees(np.arccos((np.trace(R_fix) - 1) / 2)) < 3.0 and abs(offset_ns - 5_000_000) < 3_000_000
    shutil.rmtree(scene)
