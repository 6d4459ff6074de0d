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
    state = w["width_state"].to_numpy(zero_copy_only=False)
    measured = state == "measured"
    known = measured | (state == "interpolated")  # tags are searched in every other frame at 29.97 fps (TAG_FPS)
    err = np.abs(w["gripper_width"].to_numpy(zero_copy_only=False)[known] - gt["gripper_width"].to_numpy()[known])
    assert 0.4 < measured.mean() < 0.6 and known.mean() > 0.9 and err.mean() < 0.0015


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


def test_a_scene_borrows_only_the_calibration_its_manifest_declares(staged, tmp_path) -> None:
    """issue M: gripper_calibration used to glob every other scene's calibration, so a scene's widths depended on
    which scenes had run before it. Now another scene's calibration is used only when the manifest names it, and
    the asset's output is the same before and after an undeclared scene ran."""
    from dagster import Failure, build_asset_context

    from pipelines.assets.markers import gripper_calibration
    from pipelines.resources import UmiData
    from umi_ops.artifacts import write_artifact

    res, dets = staged
    no_calib = res.videos.filter(pc.not_equal(res.videos["role"], "gripper_calibration"))
    upstream = {"videos": no_calib, "frames": res.frames, "imu": res.imu}
    root = tmp_path / "data"
    (root / "sessions" / "later").mkdir(parents=True)
    umi = UmiData(root=str(root))

    def run(scene: str, videos: dict[str, pa.Table]) -> dict[str, pa.Table]:
        out = gripper_calibration(build_asset_context(partition_key=scene, resources={"umi": umi}),
                                  video_timestamps=videos, tag_detections=dets)
        return out.value

    alone = run("later", upstream)
    # another scene with a calibration of the same gripper runs (and writes its artifacts) ...
    (root / "sessions" / "markers").mkdir(parents=True)
    write_artifact(root, "gripper_calibration", "markers",
                   run("markers", {"videos": res.videos, "frames": res.frames, "imu": res.imu}))
    after = run("later", upstream)
    for name in ("gripper_calibrations", "widths"):
        assert after[name].equals(alone[name]), f"{name} changed because an undeclared scene ran"
    assert alone["gripper_calibrations"]["status"].to_pylist() == ["error"]
    # ... and is used once the manifest declares it.
    (root / "sessions" / "later" / "manifest.yaml").write_text("gripper_calibration_from: markers\n")
    row = run("later", upstream)["gripper_calibrations"].to_pylist()[0]
    assert row["status"] == "ok" and "using the calibration of scene markers" in row["reason"]
    (root / "sessions" / "later" / "manifest.yaml").write_text("gripper_calibration_from: [nowhere]\n")
    with pytest.raises(Failure, match="scene 'nowhere', which has none"):
        run("later", upstream)


def test_tags_and_slam_resolve_the_camera_in_one_place(tmp_path) -> None:
    """issue M: tag detection used the scene's intrinsics file while SLAM used the scene's own calibration. Both
    now resolve through scene_intrinsics: the calibration, else the file, else UMI's HERO9 model, scaled."""
    from dataclasses import replace as dc_replace

    from umi_ops.camera.fisheye import UMI_HERO9_2_7K
    from umi_ops.markers.stage import scene_intrinsics

    default, src = scene_intrinsics(tmp_path, 640, 480)
    assert "HERO9" in src and (default.width, default.height) == (640, 480)
    on_file = dc_replace(UMI_HERO9_2_7K, fx=UMI_HERO9_2_7K.fx * 1.01)
    on_file.save(tmp_path / "camera_intrinsics.json")
    from_file, src = scene_intrinsics(tmp_path, 640, 480)
    assert "camera_intrinsics.json" in src and from_file.fx == pytest.approx(default.fx * 1.01)
    calibrated = dc_replace(UMI_HERO9_2_7K, fx=UMI_HERO9_2_7K.fx * 0.98)
    used, src = scene_intrinsics(tmp_path, 640, 480, calibrated)
    assert "own calibration" in src and used.fx == pytest.approx(default.fx * 0.98)
