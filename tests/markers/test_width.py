"""Calibration and width per frame on hand-made detection tables (no video)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from umi_ops import se3
from umi_ops.markers.detect import TAG_DETECTIONS_SCHEMA
from umi_ops.markers.width import (
    GRIPPER_CALIBRATIONS_SCHEMA,
    GRIPPER_WIDTHS_SCHEMA,
    calibrate_gripper,
    gripper_calibrations_table,
    widths_for_video,
)

LATERAL = 0.022  # finger tag centre outboard of the fingertip's inner face (virtual gripper)


def dets(widths: dict[int, float], tag_ids: tuple[int, int] = (0, 1), video_id: str = "s/v",
         noise: float = 0.0, seed: int = 0) -> pa.Table:
    """A detections table with both finger tags at each frame's width (frame -> width, m)."""
    rng = np.random.default_rng(seed)
    rows = []
    for f, w in sorted(widths.items()):
        for side, tag in zip((-1, 1), tag_ids, strict=True):
            T = se3.translation(side * (w / 2 + LATERAL) + rng.normal(0, noise), 0.066, 0.072)
            row = {"video_id": video_id, "frame_idx": f, "tag_id": tag, "reproj_px": 0.1}
            row.update({f"c{i}{a}": 0.0 for i in range(4) for a in "xy"})
            row.update({k: float(v[0]) for k, v in se3.pose_columns("tag", T[None]).items()})
            rows.append(row)
    return pa.Table.from_pylist(rows, schema=TAG_DETECTIONS_SCHEMA)


def calib_widths(n_cycles: int = 5, open_w: float = 0.08) -> dict[int, float]:
    t = np.arange(n_cycles * 40)
    return {int(f): float(open_w * 0.5 * (1 - np.cos(2 * np.pi * f / 40))) for f in t}


def frames(n: int, video_id: str = "s/v", fps: float = 30.0) -> pa.Table:
    return pa.table({"video_id": [video_id] * n, "frame_idx": pa.array(range(n), pa.int32()),
                     "t_ns": pa.array(np.rint(np.arange(n) / fps * 1e9).astype(np.int64))})


def test_calibration_recovers_offset_and_range() -> None:
    c = calibrate_gripper(dets(calib_widths(), noise=0.0003), (0, 1), "C3441", scene="s")
    assert c.ok and c.reason is None and c.gripper_id == 0 and c.video_id == "s/v"
    assert c.scale == 1.0
    assert c.offset == pytest.approx(-2 * LATERAL, abs=0.0007)
    assert c.min_width == pytest.approx(0.0, abs=1e-12)
    assert c.max_width == pytest.approx(0.08, abs=0.001)
    assert c.n_frames == 200
    table = gripper_calibrations_table([c])
    assert table.schema == GRIPPER_CALIBRATIONS_SCHEMA and table.num_rows == 1


def test_fingers_that_never_open_give_a_reason() -> None:
    c = calibrate_gripper(dets({f: 0.004 * (f % 2) for f in range(100)}), (0, 1), "C3441")
    assert c.status == "error" and "never open" in (c.reason or "")
    assert c.offset is None and c.n_frames == 100


def test_tags_never_seen_and_wrong_gripper_give_reasons() -> None:
    empty = pa.Table.from_pylist([], schema=TAG_DETECTIONS_SCHEMA)
    c = calibrate_gripper(empty, (0, 1), "C3441")
    assert c.status == "error" and "never seen" in (c.reason or "")
    other = calibrate_gripper(dets(calib_widths(), tag_ids=(6, 7)), (0, 1), "C3441")
    assert other.status == "error" and "wrong gripper" in (other.reason or "") and "6/7" in (other.reason or "")
    one_tag = dets(calib_widths()).filter(pa.compute.equal(pa.compute.field("tag_id"), 0))
    c1 = calibrate_gripper(one_tag, (0, 1), "C3441")
    assert "never seen together" in (c1.reason or "")
    assert gripper_calibrations_table([c, other, c1]).num_rows == 3
    with pytest.raises(ValueError, match="not a pair"):
        calibrate_gripper(empty, (0, 6), "C3441")


def test_widths_measured_interpolated_unknown() -> None:
    calib = calibrate_gripper(dets(calib_widths()), (0, 1), "C3441")
    true = {f: 0.04 + 0.0002 * f for f in range(90)}
    gaps = set(range(10, 16)) | set(range(40, 70))  # 0.2 s: interpolated; 1.0 s: unknown
    seen = {f: w for f, w in true.items() if f not in gaps and f >= 3}  # frames 0-2: before the first measurement
    out = widths_for_video(dets(seen), frames(90), calib, max_gap_s=0.5)
    assert out.schema == GRIPPER_WIDTHS_SCHEMA and out.num_rows == 90
    state = out.column("width_state").to_pylist()
    w = out.column("gripper_width").to_pylist()
    assert state[:3] == ["unknown"] * 3 and w[:3] == [None] * 3
    assert all(state[f] == "interpolated" for f in range(10, 16))
    assert all(state[f] == "unknown" and w[f] is None for f in range(40, 70))
    assert all(state[f] == "measured" for f in seen)
    for f in list(seen) + list(range(10, 16)):
        assert w[f] == pytest.approx(true[f] + 2 * LATERAL + (calib.offset or 0.0), abs=1e-9)


def test_widths_without_usable_calibration_are_unknown_and_video_filter_applies() -> None:
    bad = calibrate_gripper(pa.Table.from_pylist([], schema=TAG_DETECTIONS_SCHEMA), (0, 1), "C3441")
    out = widths_for_video(dets({f: 0.03 for f in range(10)}), frames(10), bad)
    assert set(out.column("width_state").to_pylist()) == {"unknown"}
    assert out.column("gripper_width").null_count == 10
    good = calibrate_gripper(dets(calib_widths()), (0, 1), "C3441")
    both = pa.concat_tables([frames(10, "s/a"), frames(5, "s/b")])
    with pytest.raises(ValueError, match="video_id"):
        widths_for_video(dets({}), both, good)
    out_b = widths_for_video(dets({f: 0.03 for f in range(5)}, video_id="s/b"), both, good, video_id="s/b")
    assert out_b.num_rows == 5 and out_b.column("width_state").to_pylist() == ["measured"] * 5


def test_one_finger_tag_gives_the_width_about_the_fingers_midpoint() -> None:
    """The cube hides the left tag for frames 30-59 (UMI's one-tag width); the fingers' midpoint sits off the
    camera axis (x = 5 mm), which the video's own two-tag frames reveal. A lone tag at the wrong depth is
    a stray detection and gives nothing."""
    pc = pa.compute
    calib = calibrate_gripper(dets(calib_widths()), (0, 1), "C3441")
    true = {f: 0.03 + 0.0004 * f for f in range(90)}
    table = dets(true)
    shifted = pa.Table.from_pylist([{**r, "tag_x": r["tag_x"] + 0.005} for r in table.to_pylist()],
                                   schema=TAG_DETECTIONS_SCHEMA)
    hidden = pc.and_(pc.equal(shifted["tag_id"], 0), pc.and_(pc.greater_equal(shifted["frame_idx"], 30),
                                                             pc.less(shifted["frame_idx"], 60)))
    kept = shifted.filter(pc.invert(hidden))
    stray = [{**r, "tag_z": r["tag_z"] + 0.05} for r in kept.to_pylist() if r["frame_idx"] == 70 and r["tag_id"] == 1]
    kept = pa.concat_tables([kept.filter(pc.not_equal(kept["frame_idx"], 70)),
                             pa.Table.from_pylist(stray, schema=TAG_DETECTIONS_SCHEMA)])
    out = widths_for_video(kept, frames(90), calib, max_gap_s=0.0)
    state = out.column("width_state").to_pylist()
    w = out.column("gripper_width").to_pylist()
    assert all(state[f] == "single_tag" for f in range(30, 60)) and state[29] == state[60] == "measured"
    assert state[70] == "unknown" and w[70] is None
    for f in range(30, 60):
        assert w[f] == pytest.approx(true[f] + 2 * LATERAL + (calib.offset or 0.0), abs=1e-9)
    # Without enough two-tag frames to fix the midpoint, one tag gives nothing.
    few = kept.filter(pc.or_(pc.equal(kept["tag_id"], 1), pc.less(kept["frame_idx"], 3)))
    assert "single_tag" not in widths_for_video(few, frames(90), calib).column("width_state").to_pylist()
