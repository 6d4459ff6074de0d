"""Episode, step and video tables for the dataset builder, made from the tiny virtual sessions' ground truth."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from umi_ops import se3
from umi_ops.episodes.cut import EPISODES_SCHEMA, STEPS_SCHEMA

STEP_NS = 100_000_000  # 10 Hz


def _demo_videos(summary: Any) -> list[dict[str, Any]]:
    demos = [v for v in summary.videos if v["role"] == "demo"]
    return sorted(demos, key=lambda v: v["camera"])


def videos_table(summary: Any) -> pa.Table:
    scene = summary.scene_dir.name
    rows = [{"video_id": f"{scene}/{Path(v['file_name']).stem}", "path": str(summary.scene_dir / "raw_videos" /
             v["file_name"]), "width": 0, "height": 0, "fps": 30000 / 1001} for v in summary.videos]
    return pa.Table.from_pylist(rows)


def _ground_truth(summary: Any, video: dict[str, Any]) -> pa.Table:
    return pq.read_table(summary.scene_dir / "ground_truth" / f"{Path(video['file_name']).stem}.parquet")


def make_tables(summary: Any, pieces: list[tuple[float, float]]) -> tuple[pa.Table, pa.Table]:
    """Episodes and steps for the session's (first) demo: one episode per ``(start, stop)`` fraction of its
    10 Hz grid, every gripper's nearest ground-truth frame at each grid time."""
    scene = summary.scene_dir.name
    demos = _demo_videos(summary)
    gts = [_ground_truth(summary, v) for v in demos]
    t = [np.asarray(g.column("t_ns").to_numpy()) for g in gts]
    grid = np.arange(max(x[0] for x in t), min(x[-1] for x in t), STEP_NS, dtype=np.int64)
    eps: list[dict[str, Any]] = []
    steps: list[dict[str, Any]] = []
    vids = [f"{scene}/{Path(v['file_name']).stem}" for v in demos]
    for e, (f0, f1) in enumerate(pieces):
        sel = grid[int(f0 * len(grid)):int(f1 * len(grid))]
        eid = f"{scene}/demo0-{e}"
        eps.append({"scene": scene, "episode_id": eid, "n_grippers": len(demos), "video_ids": ",".join(vids),
                    "start_t_ns": int(sel[0]), "end_t_ns": int(sel[-1]), "duration_s": (sel[-1] - sel[0]) * 1e-9,
                    "n_steps": len(sel), "valid": True, "reject_reason": None})
        near = [np.abs(tt[None, :] - sel[:, None]).argmin(axis=1) for tt in t]
        for k, tk in enumerate(sel):
            for r, g in enumerate(gts):
                j = int(near[r][k])
                row = {"episode_id": eid, "step_idx": k, "robot_idx": r, "t_ns": int(tk), "video_id": vids[r],
                       "frame_idx": int(g.column("frame_idx")[j].as_py()),
                       "gripper_width": float(g.column("gripper_width")[j].as_py())}
                for c in se3.pose_column_names("tcp"):
                    row[c] = float(g.column(c)[j].as_py())
                steps.append(row)
    return pa.Table.from_pylist(eps, schema=EPISODES_SCHEMA), pa.Table.from_pylist(steps, schema=STEPS_SCHEMA)


@pytest.fixture(scope="session")
def single_tables(tiny_session: Any) -> tuple[pa.Table, pa.Table, pa.Table]:
    """Three episodes (pieces of the one demo, with a gap between the second and third)."""
    eps, steps = make_tables(tiny_session, [(0.0, 0.35), (0.35, 0.6), (0.7, 1.0)])
    return eps, steps, videos_table(tiny_session)


@pytest.fixture(scope="session")
def bimanual_tables(tiny_bimanual: Any) -> tuple[pa.Table, pa.Table, pa.Table]:
    """Two two-gripper episodes from the bimanual demo."""
    eps, steps = make_tables(tiny_bimanual, [(0.0, 0.5), (0.5, 1.0)])
    return eps, steps, videos_table(tiny_bimanual)
