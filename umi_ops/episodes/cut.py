"""Episode cutting: demonstrations (one video, or a synchronized pair) -> episodes and steps.

A frame is usable when its trajectory state is ``tracked`` or ``inertial`` and its gripper
width is known (measured, or interpolated by the width stage across short stretches of unseen finger tags,
:data:`umi_ops.markers.width.MAX_GAP_S`: gaps are filled there, once). Per demonstration:

- unusable frames at both ends are trimmed;
- the usable run is split wherever the frames are unusable for longer than
  ``max_gap_s`` (shorter gaps keep the episode whole: the step grid takes the nearest usable
  frame, which is at most half the gap away); the stretch between two pieces is a rejected
  row ``<demo>-lost<m>`` that says which frames were dropped and why, so no demonstration time
  disappears without a reason;
- a piece shorter than ``min_duration_s`` becomes a rejected episode with the reason;
- a demo without a usable frame, or whose video was rejected upstream (e.g. an unpaired
  bimanual demo), is one rejected episode with the reason. Without a usable frame the reason says,
  per video, whether no frame was localized or no gripper width is known, and why (``notes``:
  the localization's and the width's reasons, by video id).

Steps are on a grid at ``freq_hz`` from the episode start. For two grippers the grid runs
where both are usable, and each step takes, per gripper, the nearest usable frame within
``max_sync_s`` (1/60 s, as the UMI paper does); a step without one for both grippers ends
the piece there. Each step of a pair also holds ``rel_*``: that gripper's TCP pose in the other
gripper's TCP frame (the policy's inter-gripper proprioception, docs/DESIGN.md section 7). Tables: :data:`EPISODES_SCHEMA` and :data:`STEPS_SCHEMA` (docs/DESIGN.md section 5;
the ``feasible_<robot>`` columns are added by the kinematic filter).
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from numpy.typing import NDArray

from umi_ops import se3
from umi_ops.ingest.proxy import work_step

__all__ = ["EPISODES_SCHEMA", "REJECT_KINDS", "STEPS_SCHEMA", "EpisodeConfig", "cut_episodes"]

EPISODES_SCHEMA = pa.schema([
    pa.field("scene", pa.string(), nullable=False),
    pa.field("episode_id", pa.string(), nullable=False),
    pa.field("n_grippers", pa.int32(), nullable=False),
    pa.field("video_ids", pa.string(), nullable=False),  # comma separated, robot 0 first
    pa.field("start_t_ns", pa.int64()),
    pa.field("end_t_ns", pa.int64()),
    pa.field("duration_s", pa.float64(), nullable=False),
    pa.field("n_steps", pa.int32(), nullable=False),
    pa.field("valid", pa.bool_(), nullable=False),
    pa.field("reject_reason", pa.string()),
    pa.field("reject_kind", pa.string()),  # REJECT_KINDS, null when valid
])

# What a rejected row is about, for grouping in SQL (the reason says the details).
REJECT_KINDS = ("video_rejected", "no_usable_frames", "no_overlap", "not_synchronized", "dropped_stretch",
                "too_short")

STEPS_SCHEMA = pa.schema([
    pa.field("episode_id", pa.string(), nullable=False),
    pa.field("step_idx", pa.int32(), nullable=False),
    pa.field("robot_idx", pa.int32(), nullable=False),
    pa.field("t_ns", pa.int64(), nullable=False),
    pa.field("video_id", pa.string(), nullable=False),
    pa.field("frame_idx", pa.int32(), nullable=False),
    pa.field("gripper_width", pa.float64(), nullable=False),
    *[pa.field(c, pa.float64(), nullable=False) for c in se3.pose_column_names("tcp")],
    # Two grippers: this gripper's TCP pose in the other gripper's TCP frame (null for one gripper).
    *[pa.field(c, pa.float64()) for c in se3.pose_column_names("rel")],
])

USABLE_STATES = ("tracked", "inertial")


@dataclass(frozen=True)
class EpisodeConfig:
    freq_hz: float = 10.0
    min_duration_s: float = 1.0
    max_gap_s: float = 0.1
    max_sync_s: float = 1.0 / 60.0

    def __post_init__(self) -> None:
        if not self.freq_hz > 0:
            raise ValueError(f"freq_hz must be > 0, got {self.freq_hz}")
        for name in ("min_duration_s", "max_gap_s", "max_sync_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


@dataclass
class _Track:
    video_id: str
    t_ns: NDArray[np.int64]
    frame_idx: NDArray[np.int64]
    usable: NDArray[np.bool_]
    width: NDArray[np.float64]
    tcp: dict[str, NDArray[np.float64]]
    posed: NDArray[np.bool_] | None = None  # tracked or inertial
    step: int = 1  # the video's decoded file holds every step-th frame (videos.work_step): steps take those

    @property
    def pickable(self) -> NDArray[np.bool_]:
        """Usable frames that a step may take: those whose image the dataset can decode."""
        return self.usable & (self.frame_idx % self.step == 0) if self.step > 1 else self.usable

    def why_unusable(self, notes: Mapping[str, Mapping[str, str]]) -> str:
        """What a video without a usable frame lacks, and why (``notes["pose"|"width"][video_id]``)."""
        posed = self.posed if self.posed is not None else self.usable
        if not posed.any():
            what, why = "no frame localized", notes.get("pose", {}).get(self.video_id)
        elif not np.isfinite(self.width).any():
            what, why = "no gripper width known", notes.get("width", {}).get(self.video_id)
        else:
            what, why = "no frame both localized and with a known gripper width", None
        return f"{self.video_id}: {what}" + (f" ({why})" if why else "")


def _track(video_id: str, trajectories: pa.Table, widths: pa.Table, step: int = 1) -> _Track:
    tr = trajectories.filter(pc.field("video_id") == video_id).sort_by("frame_idx")
    wd = widths.filter(pc.field("video_id") == video_id)
    w_of = dict(zip(wd.column("frame_idx").to_pylist(), wd.column("gripper_width").to_pylist(), strict=True))
    fi = np.asarray(tr.column("frame_idx").to_numpy(), dtype=np.int64)
    width = np.array([np.nan if w_of.get(int(f)) is None else float(w_of[int(f)]) for f in fi], dtype=np.float64)
    states = tr.column("state").to_pylist()
    posed = np.array([s in USABLE_STATES for s in states], dtype=bool)
    usable = posed & np.isfinite(width)
    tcp = {c: np.array(tr.column(c).to_numpy(zero_copy_only=False), dtype=np.float64)
           for c in se3.pose_column_names("tcp")}
    return _Track(video_id, np.asarray(tr.column("t_ns").to_numpy(), dtype=np.int64), fi, usable, width, tcp, posed,
                  step)


def _nearest_usable(tk: _Track, t: NDArray[np.int64], tol_ns: int) -> NDArray[np.int64]:
    """Per grid time, the row of the nearest usable frame within ``tol_ns``, else -1."""
    rows = np.flatnonzero(tk.pickable)
    if not len(rows):
        return np.full(len(t), -1, np.int64)
    ut = tk.t_ns[rows]
    j = np.clip(np.searchsorted(ut, t), 1, len(ut) - 1) if len(ut) > 1 else np.zeros(len(t), np.int64)
    cand = np.stack([j - 1, j], axis=1) if len(ut) > 1 else j[:, None]
    d = np.abs(ut[cand] - t[:, None])
    best = cand[np.arange(len(t)), np.argmin(d, axis=1)]
    return np.where(np.min(d, axis=1) <= tol_ns, rows[best], -1)


def _pieces(ok: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """Half-open runs of True."""
    if not ok.any():
        return []
    edges = np.flatnonzero(np.diff(np.r_[0, ok.astype(np.int8), 0]))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _demo_episodes(scene: str, base_id: str, tracks: list[_Track], cfg: EpisodeConfig,
                   notes: Mapping[str, Mapping[str, str]]) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    step_ns = round(1e9 / cfg.freq_hz)
    gap_tol = int(cfg.max_gap_s * 1e9 / 2) + 1
    sync_tol = int(cfg.max_sync_s * 1e9) + 1
    usable_t = [tk.t_ns[tk.pickable] for tk in tracks]
    vids = ",".join(tk.video_id for tk in tracks)
    if any(not len(u) for u in usable_t):
        none = [tk.why_unusable(notes) for tk, u in zip(tracks, usable_t, strict=True) if not len(u)]
        return [_rejected(scene, f"{base_id}-0", tracks, "no_usable_frames", f"no usable frame (tracked or inertial, with a known "
                          f"gripper width) in {'; '.join(none)}")], []
    start, end = max(int(u[0]) for u in usable_t), min(int(u[-1]) for u in usable_t)
    if end <= start:
        return [_rejected(scene, f"{base_id}-0", tracks, "no_overlap", "the grippers' usable stretches do not overlap in time")], []
    grid = np.arange(start, end + 1, step_ns, dtype=np.int64)
    tol = sync_tol if len(tracks) > 1 else max(gap_tol, step_ns // 2 + 1)
    rows = np.stack([_nearest_usable(tk, grid, tol) for tk in tracks])
    # Also split where a gripper's frames are unusable for longer than max_gap_s.
    gap_ok = np.ones(len(grid), dtype=bool)
    for tk in tracks:
        near = _nearest_usable(tk, grid, gap_tol)
        gap_ok &= near >= 0
    ok = np.all(rows >= 0, axis=0) & gap_ok
    episodes: list[dict[str, Any]] = []
    steps: list[dict[str, Any]] = []
    pieces = _pieces(ok)
    for m, ((_, b0), (a1, _)) in enumerate(itertools.pairwise(pieces)):
        episodes.append(_gap(scene, f"{base_id}-lost{m}", tracks, int(grid[b0 - 1]), int(grid[a1]),
                             rows[:, b0 - 1], rows[:, a1]))
    for n, (a, b) in enumerate(pieces):
        eid = f"{base_id}-{n}"
        t0, t1 = int(grid[a]), int(grid[b - 1])
        dur = (t1 - t0) * 1e-9
        row = {"scene": scene, "episode_id": eid, "n_grippers": len(tracks), "video_ids": vids, "start_t_ns": t0,
               "end_t_ns": t1, "duration_s": dur, "n_steps": b - a, "valid": dur >= cfg.min_duration_s,
               "reject_reason": None if dur >= cfg.min_duration_s else
               f"{dur:.2f} s long, shorter than the minimum {cfg.min_duration_s} s",
               "reject_kind": None if dur >= cfg.min_duration_s else "too_short"}
        episodes.append(row)
        if not row["valid"]:
            continue
        poses = [se3.poses_from_columns("tcp", {c: v[rows[r, a:b]] for c, v in tk.tcp.items()})
                 for r, tk in enumerate(tracks)]
        rel = ([se3.pose_columns("rel", se3.inv(poses[1 - r]) @ poses[r]) for r in range(2)]
               if len(tracks) == 2 else None)
        for k in range(a, b):
            for r, tk in enumerate(tracks):
                i = int(rows[r, k])
                steps.append({"episode_id": eid, "step_idx": k - a, "robot_idx": r, "t_ns": int(grid[k]),
                              "video_id": tk.video_id, "frame_idx": int(tk.frame_idx[i]),
                              "gripper_width": float(tk.width[i]), **{c: float(v[i]) for c, v in tk.tcp.items()},
                              **({c: float(v[k - a]) for c, v in rel[r].items()} if rel else {})})
    episodes.sort(key=lambda e: (e["start_t_ns"], e["episode_id"]))
    if not episodes:
        episodes.append(_rejected(scene, f"{base_id}-0", tracks, "not_synchronized", "no stretch where every gripper is usable "
                                  f"(frames at most {cfg.max_sync_s * 1e3:.1f} ms apart)"))
    return episodes, steps


def _gap(scene: str, eid: str, tracks: list[_Track], t0: int, t1: int, lo_rows: NDArray[np.int64],
         hi_rows: NDArray[np.int64]) -> dict[str, Any]:
    """A rejected row for the stretch between two pieces: the grid steps at ``t0`` and ``t1`` end and
    start them, taking per track the frames at rows ``lo_rows`` and ``hi_rows``."""
    parts, spans = [], []
    for tk, lo, hi in zip(tracks, lo_rows, hi_rows, strict=True):
        sel = np.zeros(len(tk.t_ns), dtype=bool)
        sel[lo + 1:hi] = ~tk.usable[lo + 1:hi]
        if sel.any():
            f = tk.frame_idx[sel]
            tracked = int((sel & np.isfinite(tk.tcp["tcp_x"])).sum())
            what = "gripper width unknown" if tracked == sel.sum() else "tracking lost"
            parts.append(f"{tk.video_id}: {what} for {int(sel.sum())} frames ({int(f[0])}-{int(f[-1])})")
            spans.append((int(tk.t_ns[sel][0]), int(tk.t_ns[sel][-1])))
    a, b = (min(x for x, _ in spans), max(y for _, y in spans)) if spans else (t0, t1)
    return {"scene": scene, "episode_id": eid, "n_grippers": len(tracks), "video_ids": ",".join(t.video_id for t in tracks),
            "start_t_ns": a, "end_t_ns": b, "duration_s": (b - a) * 1e-9, "n_steps": 0, "valid": False,
            "reject_kind": "dropped_stretch",
            "reject_reason": f"dropped {(t1 - t0) * 1e-9:.2f} s between two episodes: "
                             + ("; ".join(parts) or "the grippers' frames are more than the sync tolerance apart")}


def _rejected(scene: str, eid: str, tracks: list[_Track] | list[str], kind: str, reason: str) -> dict[str, Any]:
    ids = [t if isinstance(t, str) else t.video_id for t in tracks]
    return {"scene": scene, "episode_id": eid, "n_grippers": len(ids), "video_ids": ",".join(ids),
            "start_t_ns": None, "end_t_ns": None, "duration_s": 0.0, "n_steps": 0, "valid": False,
            "reject_reason": reason, "reject_kind": kind}


def cut_episodes(scene: str, videos: pa.Table, trajectories: pa.Table, widths: pa.Table,
                 config: EpisodeConfig | None = None,
                 notes: Mapping[str, Mapping[str, str]] | None = None) -> dict[str, pa.Table]:
    """``episodes`` and ``steps`` of every demonstration of the scene (see the module docstring).

    ``videos``: the ``videos`` table (role, status, error, pair_id, gripper_side);
    ``trajectories``: ``localized_trajectories``; ``widths``: ``gripper_widths``; ``notes``: why a video may
    have no pose (``notes["pose"][video_id]``) or no width (``notes["width"][video_id]``), for the reasons."""
    cfg = config or EpisodeConfig()
    demos = [r for r in videos.to_pylist() if r["role"] == "demo"]
    units: dict[str, list[dict[str, Any]]] = {}
    for r in demos:
        units.setdefault(r["pair_id"] or r["video_id"], []).append(r)
    episodes: list[dict[str, Any]] = []
    steps: list[dict[str, Any]] = []
    for key in sorted(units):
        rows = sorted(units[key], key=lambda r: (r["gripper_side"] != "left", r["video_id"]))
        base = key.replace("/", ":")
        bad = [r for r in rows if r["status"] != "ok"]
        if bad:
            episodes.append(_rejected(scene, f"{base}-0", [r["video_id"] for r in rows], "video_rejected",
                                      "; ".join(f"{r['file_name']}: {r['status']}" + (f" ({r['error']})" if r["error"]
                                                                                      else "") for r in bad)))
            continue
        tracks = [_track(r["video_id"], trajectories, widths, work_step(r)) for r in rows]
        e, s = _demo_episodes(scene, base, tracks, cfg, notes or {})
        episodes += e
        steps += s
    return {"episodes": pa.Table.from_pylist(episodes, schema=EPISODES_SCHEMA),
            "steps": pa.Table.from_pylist(steps, schema=STEPS_SCHEMA)}
