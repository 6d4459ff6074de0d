"""Accuracy of the marker stage against a virtual session's ground truth (docs/DESIGN.md section 6).

Only evaluations and tests read ground truth; the pipeline never does. Figures:

- width error (m): measured width minus true ``gripper_width`` over the demo frames where both
  finger tags are detected (``measured`` frames of :func:`~umi_ops.markers.width.widths_for_video`);
- one-tag width error (m): the same over the demo frames where only one finger tag is seen
  (``single_tag`` frames), and the fraction of demo frames with a width from two or one tag;
- detection rate: fraction of demo frames with both finger tags detected (the virtual finger
  tags are always in view of their own camera unless an object occludes them);
- table tag position error (m): ``|t_cam_tag - t_true|`` with ``T_cam_tag_true = inv(T_world_cam)``
  (the table tag is the world origin), over detections at 0.3 to 1 m.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from numpy.typing import NDArray

from umi_ops import se3
from umi_ops.camera.fisheye import FisheyeIntrinsics
from umi_ops.config import TagConfig
from umi_ops.markers.detect import detect_video
from umi_ops.markers.width import GripperCalibration, calibrate_gripper, finger_distances, finger_measurements

__all__ = ["evaluate_scene", "single_tag_errors", "table_tag_errors", "width_errors"]

FloatArray = NDArray[np.float64]


def width_errors(detections: pa.Table, truth: pa.Table, calibration: GripperCalibration) -> tuple[FloatArray, float]:
    """``(errors (N,) m over frames with both tags, detection rate over all frames of truth)``."""
    frames, d = finger_distances(detections, (calibration.left_tag_id, calibration.right_tag_id))
    true_w = np.asarray(truth.column("gripper_width").to_numpy(), dtype=np.float64)
    n = len(true_w)
    frames_ok = frames[frames < n]
    err = calibration.width(d[frames < n]) - true_w[frames_ok]
    return err, (len(frames_ok) / n if n else float("nan"))


def single_tag_errors(detections: pa.Table, truth: pa.Table, calibration: GripperCalibration) -> FloatArray:
    """Width errors (N,) m over the frames whose width comes from one finger tag."""
    got = finger_measurements(detections, calibration.left_tag_id, calibration.right_tag_id)
    lone = [(f, d) for f, d, state in got if state == "single_tag"]
    if not lone:
        return np.zeros(0)
    frames, d = lone[0]
    true_w = np.asarray(truth.column("gripper_width").to_numpy(), dtype=np.float64)
    ok = frames < len(true_w)
    return calibration.width(d[ok]) - true_w[frames[ok]]


def table_tag_errors(detections: pa.Table, truth: pa.Table, tag_id: int,
                     min_dist: float = 0.3, max_dist: float = 1.0) -> tuple[FloatArray, FloatArray]:
    """``(position errors (N,) m, true distances (N,) m)`` of the table tag at ``min_dist..max_dist``."""
    tag = np.asarray(detections.column("tag_id").to_numpy())
    rows = detections.filter(pa.array(tag == tag_id))
    f = np.asarray(rows.column("frame_idx").to_numpy(), dtype=np.int64)
    cols = {k: truth.column(k).to_numpy() for k in se3.pose_column_names("cam")}
    t_true = se3.inv(se3.poses_from_columns("cam", cols))[f][:, :3, 3]  # (N,3) T_cam_tag_true translation
    est = np.stack([rows.column(k).to_numpy() for k in ("tag_x", "tag_y", "tag_z")], axis=1)
    dist = np.linalg.norm(t_true, axis=1)
    sel = (dist >= min_dist) & (dist <= max_dist)
    return np.linalg.norm(est - t_true, axis=1)[sel], dist[sel]


def evaluate_scene(scene_dir: Path, tags: TagConfig | None = None) -> dict[str, Any]:
    """Run detection and calibration on a virtual scene and compare with its ground truth."""
    tags = tags or TagConfig()
    scene_dir = Path(scene_dir)
    meta = json.loads((scene_dir / "ground_truth" / "session.json").read_text())
    intr = FisheyeIntrinsics.load(scene_dir / "camera_intrinsics.json")
    videos = meta["videos"]
    dets = {v["file_name"]: detect_video(scene_dir / "raw_videos" / v["file_name"], intr, tags) for v in videos}
    truth = {v["file_name"]: pq.read_table(scene_dir / "ground_truth" / f"{Path(v['file_name']).stem}.parquet")
             for v in videos}
    calibs: dict[int, GripperCalibration] = {}
    for v in videos:
        if v["role"] == "gripper_calibration":
            g = int(v["gripper_id"])
            calibs[g] = calibrate_gripper(dets[v["file_name"]], tuple(tags.finger_tag_ids[g]),  # type: ignore[arg-type]
                                          v["serial"], scene=meta["scene"], gripper_id=g, tags=tags)
    w_err, s_err, n_frames, n_both = [], [], 0, 0
    t_err = []
    for v in videos:
        t_e, _ = table_tag_errors(dets[v["file_name"]], truth[v["file_name"]], tags.table_tag_id)
        t_err.append(t_e)
        if v["role"] != "demo" or int(v["gripper_id"]) not in calibs:
            continue
        e, rate = width_errors(dets[v["file_name"]], truth[v["file_name"]], calibs[int(v["gripper_id"])])
        w_err.append(e)
        s_err.append(single_tag_errors(dets[v["file_name"]], truth[v["file_name"]], calibs[int(v["gripper_id"])]))
        n = truth[v["file_name"]].num_rows
        n_frames += n
        n_both += round(rate * n)
    we = np.abs(np.concatenate(w_err)) if w_err else np.zeros(0)
    se = np.abs(np.concatenate(s_err)) if s_err else np.zeros(0)
    te = np.concatenate(t_err) if t_err else np.zeros(0)
    return {
        "scene": meta["scene"],
        "calibrations": [c for _, c in sorted(calibs.items())],
        "width_mae_mm": float(we.mean() * 1e3) if we.size else float("nan"),
        "width_p95_mm": float(np.percentile(we, 95) * 1e3) if we.size else float("nan"),
        "width_frames": int(we.size),
        "detection_rate": n_both / n_frames if n_frames else float("nan"),
        "single_tag_mae_mm": float(se.mean() * 1e3) if se.size else float("nan"),
        "single_tag_p95_mm": float(np.percentile(se, 95) * 1e3) if se.size else float("nan"),
        "single_tag_frames": int(se.size),
        "width_known_rate": (n_both + se.size) / n_frames if n_frames else float("nan"),
        "demo_frames": n_frames,
        "table_err_mean_mm": float(te.mean() * 1e3) if te.size else float("nan"),
        "table_err_median_mm": float(np.median(te) * 1e3) if te.size else float("nan"),
        "table_err_p95_mm": float(np.percentile(te, 95) * 1e3) if te.size else float("nan"),
        "table_detections": int(te.size),
    }
