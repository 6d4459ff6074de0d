"""Episode cutting on synthetic trajectory tables: trimming, splitting, bimanual sync, reasons."""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from umi_ops import se3
from umi_ops.episodes.cut import EpisodeConfig, cut_episodes

FPS = 30000 / 1001


def _video(vid: str, status: str = "ok", pair: str | None = None, side: str | None = None,
           error: str | None = None) -> dict:
    return {"video_id": vid, "file_name": vid.split("/")[-1] + ".MP4", "role": "demo", "status": status,
            "error": error, "pair_id": pair, "gripper_side": side}


def _traj(vid: str, n: int, lost: list[range] = (), t0_ns: int = 0, fps: float = FPS) -> tuple[list[dict], list[dict]]:
    rows, widths = [], []
    for k in range(n):
        t = t0_ns + round(k * 1e9 / fps)
        state = "lost" if any(k in r for r in lost) else "tracked"
        pose = {c: (None if state == "lost" else v) for c, v in
                se3.pose_columns("tcp", se3.translation(0.001 * k, 0.0, 0.1)[None]).items()}
        rows.append({"video_id": vid, "frame_idx": k, "t_ns": t, "state": state,
                     **{c: (None if v is None else float(v[0])) for c, v in pose.items()}})
        widths.append({"video_id": vid, "frame_idx": k, "t_ns": t, "gripper_width": 0.05, "width_state": "measured"})
    return rows, widths


def _cut(videos: list[dict], trajs: list[tuple[list[dict], list[dict]]], **cfg: float) -> dict[str, pa.Table]:
    tr = pa.Table.from_pylist([r for t in trajs for r in t[0]])
    wd = pa.Table.from_pylist([r for t in trajs for r in t[1]])
    return cut_episodes("s", pa.Table.from_pylist(videos), tr, wd, EpisodeConfig(**cfg))


def test_single_demo_is_one_episode_with_steps_at_10_hz() -> None:
    out = _cut([_video("s/A")], [_traj("s/A", 300)])
    (ep,) = out["episodes"].to_pylist()
    assert ep["valid"] and ep["reject_reason"] is None and ep["n_grippers"] == 1
    steps = out["steps"].to_pylist()
    assert ep["n_steps"] == len(steps) == 100
    # Each step takes the frame nearest to its time on the 10 Hz grid.
    assert [s["frame_idx"] for s in steps[:4]] == [0, 3, 6, 9]
    assert np.isclose(steps[10]["tcp_x"], 0.001 * steps[10]["frame_idx"])
    assert steps[10]["rel_x"] is None  # one gripper: no relative pose


def test_steps_take_the_frames_a_proxy_holds() -> None:
    # a 59.94 fps recording read through a proxy of its even frames (videos.work_step 2): every step's image exists
    out = _cut([{**_video("s/A"), "work_step": 2}], [_traj("s/A", 600, fps=60000 / 1001)])
    frames = out["steps"].column("frame_idx").to_pylist()
    assert len(frames) == 100 and all(f % 2 == 0 for f in frames)
    assert frames[:4] == [0, 6, 12, 18]  # 100 ms apart
    t = np.array(out["steps"].column("t_ns").to_pylist())
    assert np.abs(np.array(frames) * 1e9 * 1001 / 60000 - t).max() < 1e9 / 60  # the nearest even frame
    plain = _cut([_video("s/A")], [_traj("s/A", 600, fps=60000 / 1001)])["steps"].column("frame_idx").to_pylist()
    assert any(f % 2 for f in plain)  # without a proxy any frame will do


def test_lost_stretches_trim_split_and_reject_short_pieces() -> None:
    # lost: the first 15 frames, 1 s in the middle, and 80 frames before the last 20
    out = _cut([_video("s/A")], [_traj("s/A", 300, lost=[range(15), range(120, 150), range(200, 280)])])
    eps = out["episodes"].to_pylist()
    # In time order: a piece, the dropped stretch, a piece, the dropped stretch, a piece too short.
    assert [e["episode_id"] for e in eps] == ["s:A-0", "s:A-lost0", "s:A-1", "s:A-lost1", "s:A-2"]
    assert [e["valid"] for e in eps] == [True, False, True, False, False]
    assert eps[0]["start_t_ns"] >= round(15 * 1e9 / FPS) - 50_000_000  # trimmed
    assert "tracking lost for 30 frames (120-149)" in eps[1]["reject_reason"]
    assert "s/A" in eps[1]["reject_reason"] and abs(eps[1]["duration_s"] - 29 / FPS) < 1e-6
    assert "tracking lost for 80 frames (200-279)" in eps[3]["reject_reason"]
    assert "shorter than the minimum" in eps[4]["reject_reason"]
    assert [e["reject_kind"] for e in eps] == [None, "dropped_stretch", None, "dropped_stretch", "too_short"]
    assert set(out["steps"].column("episode_id").to_pylist()) == {"s:A-0", "s:A-1"}


def test_bimanual_pair_is_synchronized_and_unpaired_demos_say_why() -> None:
    videos = [_video("s/L", pair="p0", side="left"), _video("s/R", pair="p0", side="right"),
              _video("s/X", status="rejected", error="no demo of another camera overlaps it")]
    out = _cut(videos, [_traj("s/R", 200, t0_ns=10_000_000), _traj("s/L", 200), _traj("s/X", 100)])
    eps = {e["video_ids"]: e for e in out["episodes"].to_pylist()}
    pair = eps["s/L,s/R"]  # robot 0 is the left gripper
    assert pair["valid"] and pair["n_grippers"] == 2
    steps = [s for s in out["steps"].to_pylist() if s["episode_id"] == pair["episode_id"]]
    assert {s["robot_idx"] for s in steps} == {0, 1} and len(steps) == 2 * pair["n_steps"]
    by = {(s["step_idx"], s["robot_idx"]): s for s in steps}
    for k in range(pair["n_steps"]):
        assert by[(k, 0)]["video_id"] == "s/L" and by[(k, 1)]["video_id"] == "s/R"
    # Each gripper's pose in the other's TCP frame: robot 0's is the inverse of robot 1's.
    T0 = se3.poses_from_columns("rel", {c: np.array([by[(k, 0)][c] for k in range(5)]) for c in se3.pose_column_names("rel")})
    T1 = se3.poses_from_columns("rel", {c: np.array([by[(k, 1)][c] for k in range(5)]) for c in se3.pose_column_names("rel")})
    assert np.allclose(T0 @ T1, np.eye(4), atol=1e-9)
    want = by[(3, 1)]["tcp_x"] - by[(3, 0)]["tcp_x"]  # same orientation: the offset along x
    assert np.isclose(by[(3, 1)]["rel_x"], want) and abs(want) <= 0.0011
    rej = eps["s/X"]
    assert not rej["valid"] and "X.MP4: rejected" in rej["reject_reason"] and "overlaps" in rej["reject_reason"]
    assert rej["reject_kind"] == "video_rejected"


def test_a_demo_that_is_all_lost_is_rejected_with_the_reason() -> None:
    out = _cut([_video("s/A")], [_traj("s/A", 100, lost=[range(100)])])
    (ep,) = out["episodes"].to_pylist()
    assert not ep["valid"] and "no usable frame" in ep["reject_reason"] and out["steps"].num_rows == 0


def test_widths_interpolated_upstream_are_used_unknown_ones_split() -> None:
    """The width stage fills short gaps once (``interpolated``, :data:`umi_ops.markers.width.MAX_GAP_S`); the cut
    uses those widths and fills nothing more: a stretch still ``unknown`` is unusable."""
    rows, widths = _traj("s/A", 300)
    for w in widths:
        if 60 <= w["frame_idx"] < 75:  # 0.5 s of unseen finger tags, interpolated by the width stage
            w["width_state"] = "interpolated"
        if 150 <= w["frame_idx"] < 210:  # 2 s: unknown
            w["gripper_width"], w["width_state"] = None, "unknown"
    out = _cut([_video("s/A")], [(rows, widths)])
    eps = out["episodes"].to_pylist()
    assert [e["episode_id"] for e in eps] == ["s:A-0", "s:A-lost0", "s:A-1"]
    assert "gripper width unknown for 60 frames (150-209)" in eps[1]["reject_reason"]
    steps = [s for s in out["steps"].to_pylist() if s["episode_id"] == "s:A-0"]
    assert all(s["gripper_width"] == 0.05 for s in steps) and any(60 <= s["frame_idx"] < 75 for s in steps)
    for w in widths:  # the same 0.5 s left unknown: not filled again here, the episode splits there
        if 60 <= w["frame_idx"] < 75:
            w["gripper_width"], w["width_state"] = None, "unknown"
    eps = _cut([_video("s/A")], [(rows, widths)])["episodes"].to_pylist()
    assert "gripper width unknown for 15 frames (60-74)" in eps[1]["reject_reason"]
