"""SLAM accuracy against a virtual session's ground truth (evaluation only; no stage reads it).

Errors are taken in the world frame with no alignment to the ground truth: what a policy
trained on the trajectories would see.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from numpy.typing import NDArray

from umi_ops import se3

__all__ = ["VideoErrors", "relative_pose_errors", "trajectory_errors"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class VideoErrors:
    video_id: str
    frame_idx: NDArray[np.int64]
    state: list[str]
    pos_m: FloatArray  # TCP position error per frame (NaN where lost)
    rot_deg: FloatArray  # TCP rotation error per frame

    def mean(self, states: tuple[str, ...] = ("tracked",)) -> tuple[float, float]:
        m = np.array([s in states for s in self.state]) & np.isfinite(self.pos_m)
        if not m.any():
            return float("nan"), float("nan")
        return float(self.pos_m[m].mean()), float(self.rot_deg[m].mean())


def _poses(t: pa.Table, prefix: str) -> FloatArray:
    cols = {c: np.array(t.column(c).to_numpy(zero_copy_only=False), dtype=np.float64)
            for c in se3.pose_column_names(prefix)}
    bad = np.zeros(t.num_rows, dtype=bool)
    for c in cols.values():
        bad |= ~np.isfinite(c)
    for name, c in cols.items():
        c[bad] = 1.0 if name.endswith("_qw") else 0.0
    T = se3.poses_from_columns(prefix, cols)
    T[bad] = np.nan
    return T


def ground_truth(scene_dir: Path, file_name: str) -> pa.Table | None:
    p = Path(scene_dir) / "ground_truth" / f"{Path(file_name).stem}.parquet"
    return pq.read_table(p) if p.exists() else None


def trajectory_errors(scene_dir: Path, videos: pa.Table, trajectories: pa.Table) -> list[VideoErrors]:
    """Per demo video with ground truth: TCP position/rotation error of every frame."""
    names = dict(zip(videos.column("video_id").to_pylist(), videos.column("file_name").to_pylist(), strict=True))
    out = []
    for vid in sorted(set(trajectories.column("video_id").to_pylist())):
        gt = ground_truth(scene_dir, names[vid])
        if gt is None:
            continue
        tr = trajectories.filter(pc.field("video_id") == vid).sort_by("frame_idx")
        fi = tr.column("frame_idx").to_numpy().astype(np.int64)
        g = _poses(gt, "tcp")
        n = min(len(g), int(fi.max()) + 1 if len(fi) else 0)
        fi = fi[fi < n]
        T = _poses(tr, "tcp")[: len(fi)]
        Tg = g[fi]
        pos = np.linalg.norm(T[:, :3, 3] - Tg[:, :3, 3], axis=1)
        rot = np.degrees(np.array([se3.rotation_angle(a[:3, :3], b[:3, :3]) if np.isfinite(a).all() else np.nan
                                   for a, b in zip(T, Tg, strict=True)]))
        out.append(VideoErrors(vid, fi, tr.column("state").to_pylist()[: len(fi)], pos, rot))
    return out


def relative_pose_errors(scene_dir: Path, videos: pa.Table, trajectories: pa.Table,
                         pairs: list[tuple[str, str]]) -> list[tuple[str, str, float, float]]:
    """For bimanual video pairs ``(a, b)``: mean error of ``T_tcpA_tcpB`` over frames both track.

    Frames are paired by time (nearest frame of ``b`` to each of ``a``'s, within half a frame)."""
    names = dict(zip(videos.column("video_id").to_pylist(), videos.column("file_name").to_pylist(), strict=True))
    out = []
    for a, b in pairs:
        ga, gb = ground_truth(scene_dir, names[a]), ground_truth(scene_dir, names[b])
        if ga is None or gb is None:
            continue
        ta = trajectories.filter(pc.field("video_id") == a).sort_by("frame_idx")
        tb = trajectories.filter(pc.field("video_id") == b).sort_by("frame_idx")
        Ta, Tb = _poses(ta, "tcp"), _poses(tb, "tcp")
        # Ground truth on the true clock: pair frames by true time, compare relative poses.
        tta = np.asarray(ga.column("t_true_s").to_numpy())[: len(Ta)]
        ttb = np.asarray(gb.column("t_true_s").to_numpy())[: len(Tb)]
        Ga, Gb = _poses(ga, "tcp")[: len(Ta)], _poses(gb, "tcp")[: len(Tb)]
        sa = ta.column("state").to_pylist()
        sb = tb.column("state").to_pylist()
        pe, re = [], []
        for i in range(len(tta)):
            j = int(np.argmin(np.abs(ttb - tta[i])))
            if abs(ttb[j] - tta[i]) > 0.02 or sa[i] != "tracked" or sb[j] != "tracked":
                continue
            rel = se3.inv(Ta[i]) @ Tb[j]
            rel_gt = se3.inv(Ga[i]) @ Gb[j]
            pe.append(np.linalg.norm(rel[:3, 3] - rel_gt[:3, 3]))
            re.append(np.degrees(se3.rotation_angle(rel[:3, :3], rel_gt[:3, :3])))
        if pe:
            out.append((a, b, float(np.mean(pe)), float(np.mean(re))))
    return out
