"""Ingest of the tiny virtual sessions: roles, gripper ids and pairing equal the ground truth;
frames and IMU tables; schemas; determinism; inputs untouched."""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

from umi_ops.ingest.registry import scan_raw_videos
from umi_ops.ingest.videos import FRAMES_SCHEMA, IMU_SCHEMA, VIDEOS_SCHEMA, IngestResult

FRAME_NS = 1001 * 1_000_000_000 / 30000


def _rows(result: IngestResult) -> dict[str, dict[str, Any]]:
    return {r["file_name"]: r for r in result.videos.to_pylist()}


def test_single_gripper_roles_match_ground_truth(tiny_session: Any, tiny_ingest: IngestResult, truth: Any) -> None:
    gt = truth(tiny_session.scene_dir)
    rows = _rows(tiny_ingest)
    assert sorted(rows) == sorted(gt)
    for name, g in gt.items():
        r = rows[name]
        assert r["status"] == "ok", r["error"]
        assert r["error"] is None
        assert r["role"] == g["role"], (name, r["role_reason"])
        assert r["gripper_id"] == g["gripper_id"], (name, r["role_reason"])
        assert r["finger_tag_ids"] == ",".join(str(i) for i in g["finger_tag_ids"])
        assert r["camera_serial"] == g["serial"]
        assert r["camera_model"] == "HERO9 Black"
        assert r["pair_id"] is None and r["gripper_side"] is None
        assert r["start_t_ns"] == g["start_time_ns"]
        assert r["n_frames"] == g["n_frames"]
        assert r["role_reason"].startswith(g["role"])
        assert r["video_id"] == f"{tiny_session.scene_dir.name}/{name.removesuffix('.MP4')}"


def test_bimanual_roles_gripper_ids_and_pairing(tiny_bimanual: Any, bi_ingest: IngestResult, truth: Any) -> None:
    scene = tiny_bimanual.scene_dir.name
    gt = truth(tiny_bimanual.scene_dir)
    rows = _rows(bi_ingest)
    assert sorted(rows) == sorted(gt)
    for name, g in gt.items():
        r = rows[name]
        assert r["status"] == "ok", r["error"]
        assert (r["role"], r["gripper_id"], r["camera_serial"]) == (g["role"], g["gripper_id"], g["serial"]), (
            name, r["role_reason"])
        assert (r["pair_id"] is None) == (g["pair_id"] is None)
    # One demonstration of both grippers: the same pair id, gripper 0 on the left.
    gt_pairs: dict[str, set[str]] = {}
    for name, g in gt.items():
        if g["pair_id"]:
            gt_pairs.setdefault(g["pair_id"], set()).add(name)
    ours: dict[str, set[str]] = {}
    for name, r in rows.items():
        if r["pair_id"]:
            ours.setdefault(r["pair_id"], set()).add(name)
    assert sorted(map(sorted, ours.values())) == sorted(map(sorted, gt_pairs.values()))
    assert set(ours) == {f"{scene}/pair000"}
    sides = {rows[n]["gripper_id"]: rows[n]["gripper_side"] for n in ours[f"{scene}/pair000"]}
    assert sides == {0: "left", 1: "right"}
    for n in ours[f"{scene}/pair000"]:
        reason = rows[n]["role_reason"]
        assert "bimanual" in reason and f"is {rows[n]['gripper_side']}" in reason


def test_frames_table(tiny_session: Any, tiny_ingest: IngestResult) -> None:
    frames = tiny_ingest.frames
    assert frames.schema == FRAMES_SCHEMA
    for r in tiny_ingest.videos.to_pylist():
        f = frames.filter(pc.equal(frames["video_id"], r["video_id"]))
        assert f.num_rows == r["n_frames"]
        idx = f["frame_idx"].to_numpy()
        t = f["t_ns"].to_numpy()
        assert np.array_equal(idx, np.arange(r["n_frames"]))
        assert t[0] == r["start_t_ns"]
        assert np.all(np.abs(np.diff(t) - FRAME_NS) <= 1)  # 1/fps, ns-truncated
        assert r["end_t_ns"] == r["start_t_ns"] + r["n_frames"] * 1001 * 1_000_000_000 // 30000
        gt = pq.read_table(tiny_session.scene_dir / "ground_truth" / f"{r['file_name'][:-4]}.parquet")
        assert np.max(np.abs(gt["t_ns"].to_numpy() - t)) <= 1  # the renderer's frame times
    ids = frames["video_id"].to_pylist()
    assert ids == sorted(ids)


def test_imu_table(tiny_session: Any, tiny_ingest: IngestResult, truth: Any) -> None:
    imu = tiny_ingest.imu
    gt = truth(tiny_session.scene_dir)
    assert imu.schema == IMU_SCHEMA
    for r in tiny_ingest.videos.to_pylist():
        s = imu.filter(pc.equal(imu["video_id"], r["video_id"]))
        assert s.num_rows == r["n_imu"] == gt[r["file_name"]]["n_imu_samples"]
        t = s["t_ns"].to_numpy()
        assert np.all(np.diff(t) > 0)
        assert t[0] >= r["start_t_ns"] - 50_000_000 and t[-1] <= r["end_t_ns"] + 50_000_000
        assert 190 < r["imu_rate_hz"] < 210
        acc = np.stack([s[c].to_numpy() for c in ("ax", "ay", "az")], axis=1)
        assert 8.5 < np.linalg.norm(acc.mean(axis=0)) < 11.0  # gravity (plus hand motion)
        true = pq.read_table(tiny_session.scene_dir / "ground_truth" / f"{r['file_name'][:-4]}_imu.parquet")
        g_true = np.stack([true[f"g{a}_true"].to_numpy() for a in "xyz"], axis=1)
        g_meas = np.stack([s[c].to_numpy() for c in ("gx", "gy", "gz")], axis=1)
        assert np.median(np.abs(g_meas - g_true)) < 0.05  # camera frame, rad/s
    calib = next(r for r in tiny_ingest.videos.to_pylist() if r["role"] == "gripper_calibration")
    assert calib["gyro_mean_rad_s"] < 0.2 and calib["finger_cycles"] >= 3


def test_videos_schema_and_order(tiny_ingest: IngestResult, bi_ingest: IngestResult) -> None:
    for res in (tiny_ingest, bi_ingest):
        v = res.videos
        assert v.schema == VIDEOS_SCHEMA
        names = v["file_name"].to_pylist()
        assert names == sorted(names)
        ids = v["video_id"].to_pylist()
        assert len(set(ids)) == len(ids)
        assert set(v["status"].to_pylist()) == {"ok"}
        assert all(e is None for e in v["error"].to_pylist())


def test_deterministic_and_inputs_untouched(tiny_session: Any, tiny_ingest: IngestResult, ingest: Any) -> None:
    before = scan_raw_videos(tiny_session.scene_dir)
    again = ingest(tiny_session.scene_dir)
    after = scan_raw_videos(tiny_session.scene_dir)
    assert again.videos.equals(tiny_ingest.videos)
    assert again.frames.equals(tiny_ingest.frames)
    assert again.imu.equals(tiny_ingest.imu)
    assert before["sha256"].to_pylist() == after["sha256"].to_pylist() == tiny_ingest.videos["sha256"].to_pylist()
    assert before["mtime_ns"].to_pylist() == after["mtime_ns"].to_pylist()


def test_progress_reports_every_file(tiny_session: Any, ingest: Any) -> None:
    calls: list[tuple[int, int]] = []
    ingest(tiny_session.scene_dir, progress=lambda done, total: calls.append((done, total)))
    assert calls == [(1, 3), (2, 3), (3, 3)]
