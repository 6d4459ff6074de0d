"""Accuracy and bad input on a small virtual session (480x360, one demo), against ground truth."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from umi_ops.config import TagConfig
from umi_ops.markers.detect import TAG_DETECTIONS_SCHEMA, detect_video
from umi_ops.markers.evaluate import table_tag_errors, width_errors
from umi_ops.markers.width import calibrate_gripper, widths_for_video


def calibration(s):  # the session's gripper 0 calibration
    v = s.videos["gripper_calibration"]
    return calibrate_gripper(s.detections["gripper_calibration"], (0, 1), v["serial"], scene="markers")


def test_calibration_of_the_virtual_gripper(marker_session) -> None:
    c = calibration(marker_session)
    assert c.ok, c.reason
    assert abs(-c.offset - 0.044) < 0.003  # two tag laterals of 22 mm, up to tag-pose bias
    assert abs(c.max_width - 0.08) < 0.003
    assert c.n_frames >= 0.95 * marker_session.videos["gripper_calibration"]["n_frames"]


def test_width_accuracy_and_detection_rate_on_the_demo(marker_session) -> None:
    truth = pq.read_table(marker_session.gt_path("demo"))
    err, rate = width_errors(marker_session.detections["demo"], truth, calibration(marker_session))
    mae, p95 = np.mean(np.abs(err)) * 1e3, np.percentile(np.abs(err), 95) * 1e3
    assert rate >= 0.98, f"both finger tags detected in {100 * rate:.1f} % of demo frames"
    assert mae <= 1.5 and p95 <= 4.0, f"width MAE {mae:.2f} mm, p95 {p95:.2f} mm"


def test_widths_for_the_demo_follow_the_truth(marker_session) -> None:
    s = marker_session
    truth = pq.read_table(s.gt_path("demo"))
    frames = pa.table({"video_id": ["markers/GH"] * truth.num_rows, "frame_idx": truth.column("frame_idx"),
                       "t_ns": truth.column("t_ns")})
    out = widths_for_video(s.detections["demo"], frames, calibration(s))
    w = np.asarray(out.column("gripper_width").to_numpy(zero_copy_only=False), dtype=np.float64)
    ok = ~np.isnan(w)
    assert ok.mean() >= 0.98
    assert np.mean(np.abs(w[ok] - truth.column("gripper_width").to_numpy()[ok])) <= 0.0015


def test_table_tag_position_at_working_distance(marker_session) -> None:
    errs, dists = [], []
    for role in ("mapping", "demo"):
        e, d = table_tag_errors(marker_session.detections[role], pq.read_table(marker_session.gt_path(role)), 13)
        errs.append(e)
        dists.append(d)
    e = np.concatenate(errs)
    assert e.size >= 20 and np.concatenate(dists).min() >= 0.3
    # Mean and median per-frame error (single frames of motion blur or a finger at the tag are worse).
    assert np.median(e) <= 0.003, f"table tag median error {np.median(e) * 1e3:.1f} mm"
    assert np.mean(e) <= 0.005, f"table tag mean error {np.mean(e) * 1e3:.1f} mm"


def test_wrong_dictionary_gives_a_reason(marker_session) -> None:
    tags = replace(TagConfig(), dictionary="DICT_6X6_50")
    d = detect_video(marker_session.video_path("gripper_calibration"), marker_session.intr, tags, stride=10)
    assert d.num_rows == 0 and d.schema == TAG_DETECTIONS_SCHEMA
    c = calibrate_gripper(d, (0, 1), "C3441", tags=tags)
    assert c.status == "error" and "never seen" in (c.reason or "") and "DICT_6X6_50" in (c.reason or "")


def test_calibration_video_of_the_wrong_gripper_gives_a_reason(marker_session) -> None:
    c = calibrate_gripper(marker_session.detections["gripper_calibration"], (6, 7), "C3441")
    assert c.status == "error" and c.gripper_id == 1
    assert "gripper 0's finger tags 0/1" in (c.reason or "")


def test_video_without_tags(tmp_path: Path, marker_session) -> None:
    path = tmp_path / "blank.mp4"
    rng = np.random.default_rng(0)
    with av.open(str(path), "w") as out:
        stream = out.add_stream("libx264", rate=30)
        stream.width, stream.height, stream.pix_fmt = 480, 360, "yuv420p"
        for _ in range(12):
            img = (rng.integers(0, 255, (360, 480, 3)) // 2 + 64).astype(np.uint8)
            out.mux(stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")))
        out.mux(stream.encode(None))
    seen: list[int] = []
    d = detect_video(path, marker_session.intr, TagConfig(), progress=seen.append)
    assert d.num_rows == 0 and seen == list(range(12))
    c = calibrate_gripper(d, (0, 1), None)
    assert c.status == "error" and "never seen" in (c.reason or "")


def test_table_tag_range_is_unbiased(marker_session) -> None:
    """Corners from the tag's edges, not cornerSubPix: the tag does not look smaller (farther) than it is."""
    from umi_ops import se3

    rows = marker_session.detections["mapping"]
    rows = rows.filter(pa.array(np.asarray(rows.column("tag_id").to_numpy()) == 13))
    truth = pq.read_table(marker_session.gt_path("mapping"))
    cols = {k: truth.column(k).to_numpy() for k in se3.pose_column_names("cam")}
    t_true = se3.inv(se3.poses_from_columns("cam", cols))[rows.column("frame_idx").to_numpy()][:, :3, 3]
    est = np.stack([rows.column(k).to_numpy() for k in ("tag_x", "tag_y", "tag_z")], axis=1)
    ratio = np.linalg.norm(est, axis=1) / np.linalg.norm(t_true, axis=1) - 1
    assert len(ratio) >= 10
    assert abs(np.median(ratio)) < 0.004, f"range bias {np.median(ratio) * 100:.2f} %"
