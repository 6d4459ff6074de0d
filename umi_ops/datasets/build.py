"""Build a training dataset from selected episodes: UMI zarr replay buffer and LeRobot v3.0 exports.

One episode at a time: its low-dimensional streams come from the ``steps`` table, its images
are decoded from the source MP4s frame by frame (at each step's ``video_id, frame_idx``),
centre-cropped and resized (no undistortion), optionally mirror-swapped, and written in
batches of ``write_batch`` frames to both exports; normalization statistics are folded in
as they pass. Memory is bounded by one batch of images per camera, one episode's low-dim
arrays and the input tables, whatever the number of episodes.

Output (``out_dir``), built in a temporary folder beside it and renamed into place at the
end, so an interrupted build leaves the previous dataset as it was::

    replay_buffer.zarr/   UMI's replay buffer (:mod:`umi_ops.datasets.zarr_export`)
    replay_buffer.zarr.zip  the same, zipped as UMI's UmiDataset opens it (``export_zarr_zip``)
    lerobot/              LeRobot v3.0 (:mod:`umi_ops.datasets.lerobot_export`)
    stats.json            per UMI stream (robot0_eef_pos, ..., camera0_rgb): min, max, mean, std, count
    episodes.parquet      episode_index -> episode_id, scene, n_steps, from_index, to_index
    dataset_info.json     :class:`DatasetInfo` (paths relative to ``out_dir``)

Per robot ``i`` (0 = left, 1 = right gripper) and step: ``robot{i}_eef_pos`` (TCP position,
world frame, m), ``robot{i}_eef_rot_axis_angle`` (rotation vector of the TCP orientation in the
world frame, continuous along the episode: no jump where the angle passes pi, so lengths may exceed
pi), ``robot{i}_gripper_width`` (m), ``robot{i}_demo_start_pose`` /
``robot{i}_demo_end_pose`` (position + rotation vector of the episode's first / last step,
repeated on every step, as UMI's replay buffer has them) and ``camera{i}_rgb``.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from umi_ops import se3
from umi_ops.artifacts import make_temp_dir, temp_prefix
from umi_ops.datasets.config import DatasetConfig, DatasetInfo
from umi_ops.datasets.frames import FramePool, VideoReadError
from umi_ops.datasets.images import ImagePrep
from umi_ops.datasets.lerobot_export import LeRobotWriter, VideoSettings
from umi_ops.datasets.stats import ImageStats, RunningStats
from umi_ops.datasets.zarr_export import ReplayBufferWriter, lowdim_keys, zip_replay_buffer
from umi_ops.ingest.proxy import work_step

__all__ = ["build_dataset"]

Progress = Callable[[int, int], None]
_TCP = se3.pose_column_names("tcp")
_STEP_COLUMNS = ("episode_id", "step_idx", "robot_idx", "t_ns", "video_id", "frame_idx", "gripper_width", *_TCP)


@dataclass
class _Plan:
    episode_ids: list[str]
    scenes: list[str]
    rows: list[tuple[int, int]]  # per episode, its rows in the sorted step columns
    n_robots: int
    fps: int
    cols: dict[str, NDArray[Any]]  # sorted by episode_id, step_idx, robot_idx; video_id as codes
    video_names: list[str]  # video_id code -> video_id
    video_paths: dict[str, Path]
    source_video_size: tuple[int, int] | None = None  # (width, height) of every video used; None if they differ
    video_steps: dict[str, int] = field(default_factory=dict)  # video_id -> its file's videos.work_step (default 1)


def _require(table: pa.Table, name: str, columns: tuple[str, ...] | list[str]) -> None:
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise ValueError(f"the {name} table lacks column(s) {missing}")


def _plan(episodes: pa.Table, steps: pa.Table, videos: pa.Table, cfg: DatasetConfig) -> _Plan:
    _require(episodes, "episodes", ["episode_id", "n_grippers"])
    _require(steps, "steps", list(_STEP_COLUMNS))
    _require(videos, "videos", ["video_id", "path"])
    if episodes.num_rows == 0:
        raise ValueError("no episodes to build a dataset from")
    ids = [str(x) for x in episodes.column("episode_id").to_pylist()]
    if len(set(ids)) != len(ids):
        dup = sorted({x for x in ids if ids.count(x) > 1})
        raise ValueError(f"episode ids repeat in the episodes table: {dup[:5]}")
    if "valid" in episodes.column_names:
        bad = [i for i, v in zip(ids, episodes.column("valid").to_pylist(), strict=True) if not v]
        if bad:
            raise ValueError(f"{len(bad)} episode(s) passed in are not valid (e.g. {bad[0]}); select valid ones")
    grippers = {int(g) for g in episodes.column("n_grippers").to_pylist()}
    if len(grippers) != 1:
        raise ValueError(f"episodes mix {sorted(grippers)} grippers; build one dataset per gripper count")
    n_robots = grippers.pop()
    if n_robots < 1:
        raise ValueError(f"n_grippers must be >= 1, got {n_robots}")
    scenes = ([str(s) for s in episodes.column("scene").to_pylist()] if "scene" in episodes.column_names
              else [""] * len(ids))

    wanted = steps.filter(pc.is_in(steps.column("episode_id"), value_set=pa.array(ids, pa.string())))
    wanted = wanted.sort_by([("episode_id", "ascending"), ("step_idx", "ascending"), ("robot_idx", "ascending")])
    cols: dict[str, NDArray[Any]] = {}
    names: dict[str, list[str]] = {}
    for c in _STEP_COLUMNS:
        if c in ("episode_id", "video_id"):  # integer codes: no Python string per step
            enc = wanted.column(c).combine_chunks().dictionary_encode()
            cols[c] = np.asarray(enc.indices.to_numpy(zero_copy_only=False), dtype=np.int64)
            names[c] = [str(x) for x in enc.dictionary.to_pylist()]
        else:
            cols[c] = wanted.column(c).to_numpy(zero_copy_only=False)
    sid = cols["episode_id"]
    cuts = np.flatnonzero(sid[1:] != sid[:-1]) + 1 if len(sid) else np.zeros(0, np.int64)
    starts = np.r_[0, cuts] if len(sid) else np.zeros(0, np.int64)
    stops = np.r_[cuts, len(sid)] if len(sid) else np.zeros(0, np.int64)
    span = {names["episode_id"][sid[a]]: (int(a), int(b)) for a, b in zip(starts, stops, strict=True)}
    n_steps_col = episodes.column("n_steps").to_pylist() if "n_steps" in episodes.column_names else [None] * len(ids)
    rows: list[tuple[int, int]] = []
    dts: list[NDArray[np.int64]] = []
    for eid, n_declared in zip(ids, n_steps_col, strict=True):
        if eid not in span:
            raise ValueError(f"episode {eid}: no rows in the steps table")
        a, b = span[eid]
        if (b - a) % n_robots:
            raise ValueError(f"episode {eid}: {b - a} step rows is not a multiple of its {n_robots} gripper(s)")
        n = (b - a) // n_robots
        if n_declared is not None and int(n_declared) != n:
            raise ValueError(f"episode {eid}: the episodes table says {n_declared} steps, the steps table has {n}")
        robot = cols["robot_idx"][a:b].reshape(n, n_robots)
        step = cols["step_idx"][a:b].reshape(n, n_robots)
        if not (robot == np.arange(n_robots)).all():
            raise ValueError(f"episode {eid}: every step needs one row per robot_idx 0..{n_robots - 1}")
        if not (step == step[:, :1]).all() or (n > 1 and not (np.diff(step[:, 0]) == 1).all()):
            raise ValueError(f"episode {eid}: step_idx must run consecutively, one value per step")
        dts.append(np.diff(cols["t_ns"][a:b].reshape(n, n_robots)[:, 0]))
        rows.append((a, b))
    fps = _fps(np.concatenate(dts) if dts else np.zeros(0, np.int64), cfg.fps)

    # The file later stages decode: the working-resolution proxy when ingest wrote one (umi_ops.ingest.proxy).
    table = {str(r["video_id"]): r.get("work_path") or r["path"] for r in videos.to_pylist()}
    steps = {str(r["video_id"]): work_step(r) for r in videos.to_pylist()}
    video_paths: dict[str, Path] = {}
    video_names = names["video_id"]
    for vid in (video_names[k] for k in np.unique(cols["video_id"]).tolist()):
        if vid not in table:
            raise VideoReadError(f"video {vid!r} (used by the steps) is not in the videos table")
        if table[vid] is None:
            raise VideoReadError(f"video {vid!r} has no path in the videos table")
        p = Path(str(table[vid]))
        if not p.is_file():
            raise VideoReadError(f"{p}: video file of {vid!r} not found")
        video_paths[vid] = p
    return _Plan(ids, scenes, rows, n_robots, fps, cols, video_names, video_paths,
                 _source_size(videos, set(video_paths)), {v: steps[v] for v in video_paths})


def _source_size(videos: pa.Table, used: set[str]) -> tuple[int, int] | None:
    """(width, height) shared by the ``used`` videos' decoded files, from the videos table's ``work_width``/
    ``work_height`` (the proxy's), else ``width``/``height`` (the ingest's); None when they differ or the table
    does not say."""
    if not {"width", "height"} <= set(videos.column_names):
        return None
    rows = [r for r in videos.to_pylist() if str(r["video_id"]) in used]
    sizes = {(int(r.get("work_width") or r["width"]), int(r.get("work_height") or r["height"]))
             for r in rows if r["width"] and r["height"]}
    return next(iter(sizes)) if len(sizes) == 1 else None


def _fps(dt_ns: NDArray[np.int64], fixed: int | None) -> int:
    dt = dt_ns[dt_ns > 0]
    if not len(dt):
        if fixed is None:
            raise ValueError("cannot measure the step rate (no episode has two steps); set DatasetConfig.fps")
        return fixed
    measured = 1e9 / float(np.median(dt))
    fps = fixed if fixed is not None else round(measured)
    if abs(measured - fps) > 0.01 * fps:
        want = f"DatasetConfig.fps = {fixed}" if fixed is not None else "a whole number of steps per second"
        raise ValueError(f"the steps come at {measured:.3f} Hz, not {want} (LeRobot needs a whole fps)")
    return fps


def _rotvec(q_wxyz: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation vectors of one episode's orientations, continuous along it (:func:`umi_ops.se3.unwrap_rotvec`)."""
    return se3.unwrap_rotvec(Rotation.from_quat(q_wxyz, scalar_first=True).as_rotvec())


def _episode_lowdim(cols: dict[str, NDArray[Any]], a: int, b: int, n_robots: int
                    ) -> tuple[dict[str, NDArray[Any]], NDArray[np.float32]]:
    """UMI low-dim arrays of one episode and its LeRobot state (n, 7 * n_robots)."""
    n = (b - a) // n_robots
    out: dict[str, NDArray[Any]] = {}
    state: list[NDArray[np.float64]] = []
    for i in range(n_robots):
        def col(c: str, i: int = i) -> NDArray[np.float64]:
            return np.asarray(cols[c][a:b], dtype=np.float64).reshape(n, n_robots)[:, i]
        pos = np.stack([col("tcp_x"), col("tcp_y"), col("tcp_z")], axis=1)
        rot = _rotvec(np.stack([col("tcp_qw"), col("tcp_qx"), col("tcp_qy"), col("tcp_qz")], axis=1))
        width = col("gripper_width")[:, None]
        pose6 = np.concatenate([pos, rot], axis=1)
        out[f"robot{i}_eef_pos"] = pos.astype(np.float32)
        out[f"robot{i}_eef_rot_axis_angle"] = rot.astype(np.float32)
        out[f"robot{i}_gripper_width"] = width.astype(np.float32)
        out[f"robot{i}_demo_start_pose"] = np.repeat(pose6[:1], n, axis=0)
        out[f"robot{i}_demo_end_pose"] = np.repeat(pose6[-1:], n, axis=0)
        state.append(np.concatenate([pos, rot, width], axis=1))
    return out, np.concatenate(state, axis=1).astype(np.float32)


def _replace_dir(tmp: Path, out: Path) -> None:
    """Rename ``tmp`` to ``out``, replacing an existing ``out`` (the old one is removed only once the new is there)."""
    if not out.exists():
        os.replace(tmp, out)
        return
    trash = out.with_name(f"{temp_prefix(out.name)}old")
    if trash.exists():
        shutil.rmtree(trash)
    os.replace(out, trash)
    try:
        os.replace(tmp, out)
    except BaseException:
        os.replace(trash, out)
        raise
    shutil.rmtree(trash, ignore_errors=True)


def build_dataset(episodes: pa.Table, steps: pa.Table, videos: pa.Table, out_dir: Path | str,
                  config: DatasetConfig | None = None, progress: Progress | None = None) -> DatasetInfo:
    """Build the training dataset of ``episodes`` (in their table order) into ``out_dir``.

    ``steps``: one row per (episode_id, step_idx, robot_idx) (:data:`umi_ops.episodes.cut.STEPS_SCHEMA`);
    ``videos``: at least ``video_id, path``. ``progress(done, total)`` is called after each episode.
    Errors (a missing video, a frame past the end of its video, inconsistent steps) name the
    file or episode and the reason; nothing under ``out_dir`` changes unless the build completes."""
    t_start = time.perf_counter()
    cfg = config or DatasetConfig()
    out = Path(out_dir).absolute()
    plan = _plan(episodes, steps, videos, cfg)
    tmp = make_temp_dir(out)
    try:
        info = _write(plan, tmp, cfg, progress)
        _replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    info.seconds = time.perf_counter() - t_start
    info.paths = {k: out / p.relative_to(tmp) for k, p in info.paths.items()}
    return info


def _write(plan: _Plan, root: Path, cfg: DatasetConfig, progress: Progress | None) -> DatasetInfo:
    R, hw = plan.n_robots, (cfg.image_height, cfg.image_width)
    attrs = {"umi_ops": {"fps": plan.fps, "task": cfg.task, "n_robots": R, "mirror_swap": cfg.mirror_swap}}
    zw = (ReplayBufferWriter(root / "replay_buffer.zarr", R, hw, image_codec=cfg.zarr_image_codec,
                             jpeg_quality=cfg.jpeg_quality, lowdim_chunk=cfg.zarr_lowdim_chunk, attrs=attrs)
          if cfg.export_zarr else None)
    lw = (LeRobotWriter(root / "lerobot", plan.fps, R, hw, cfg.task, robot_type=cfg.robot_type,
                        video=VideoSettings(cfg.video_codec, cfg.video_crf, cfg.video_gop, cfg.video_preset),
                        chunks_size=cfg.chunks_size, data_files_size_in_mb=cfg.data_files_size_in_mb,
                        video_files_size_in_mb=cfg.video_files_size_in_mb)
          if cfg.export_lerobot else None)
    prep = ImagePrep(cfg.image_width, cfg.image_height, cfg.mirror_swap, cfg.mirror_polygons)
    pool = FramePool(plan.video_paths, max_open=cfg.max_open_videos, steps=plan.video_steps)
    stats: dict[str, RunningStats | ImageStats] = {k: RunningStats(s) for k, (s, _) in lowdim_keys(R).items()}
    for i in range(R):
        stats[f"camera{i}_rgb"] = ImageStats()
    ep_rows: list[dict[str, Any]] = []
    total = 0
    vid, fidx = plan.cols["video_id"], plan.cols["frame_idx"]
    try:
        for e, (a, b) in enumerate(plan.rows):
            n = (b - a) // R
            lowdim, state = _episode_lowdim(plan.cols, a, b, R)
            action = np.concatenate([state[1:], state[-1:]], axis=0)
            if zw is not None:
                zw.begin_episode(n, lowdim)
            if lw is not None:
                lw.begin_episode()
            ep_images: dict[int, ImageStats] = {}
            for i in range(R):
                vids = vid[a:b].reshape(n, R)[:, i]
                frames_idx = fidx[a:b].reshape(n, R)[:, i]
                ist = ImageStats()
                for k0 in range(0, n, cfg.write_batch):
                    k1 = min(n, k0 + cfg.write_batch)
                    batch = np.stack([prep(pool.get(plan.video_names[vids[k]], int(frames_idx[k]))) for k in range(k0, k1)])
                    if zw is not None:
                        zw.write_images(i, k0, batch)
                    if lw is not None:
                        lw.add_frames(i, batch)
                    ist.update(batch)
                ep_images[i] = ist
                stats[f"camera{i}_rgb"].merge(ist)  # type: ignore[arg-type]
            for key, v in lowdim.items():
                stats[key].update(v)  # type: ignore[union-attr]
            if zw is not None:
                zw.end_episode()
            if lw is not None:
                lw.end_episode(state, action, ep_images,
                               extra={"umi/episode_id": plan.episode_ids[e], "umi/scene": plan.scenes[e]})
            ep_rows.append({"episode_index": e, "episode_id": plan.episode_ids[e], "scene": plan.scenes[e],
                            "n_steps": n, "from_index": total, "to_index": total + n})
            total += n
            if progress is not None:
                progress(e + 1, len(plan.rows))
    finally:
        pool.close()
    paths: dict[str, Path] = {"root": root}
    if zw is not None:
        paths["zarr"] = zw.path
        if cfg.export_zarr_zip:
            paths["zarr_zip"] = zip_replay_buffer(zw.path, root / "replay_buffer.zarr.zip")
    if lw is not None:
        lw.close()
        paths["lerobot"] = lw.root
    (root / "stats.json").write_text(json.dumps({k: s.to_dict() for k, s in stats.items()}, indent=2))
    paths["stats"] = root / "stats.json"
    pq.write_table(pa.Table.from_pylist(ep_rows, schema=pa.schema([
        ("episode_index", pa.int64()), ("episode_id", pa.string()), ("scene", pa.string()),
        ("n_steps", pa.int64()), ("from_index", pa.int64()), ("to_index", pa.int64())])),
        str(root / "episodes.parquet"))
    paths["episodes"] = root / "episodes.parquet"
    features: dict[str, dict[str, Any]] = {k: {"dtype": dt, "shape": list(s)} for k, (s, dt) in lowdim_keys(R).items()}
    for i in range(R):
        features[f"camera{i}_rgb"] = {"dtype": "uint8", "shape": [*hw, 3]}
    info = DatasetInfo(n_episodes=len(plan.rows), n_frames=total, fps=plan.fps, n_robots=R, image_size=hw,
                       features=features, paths=paths, config=cfg, episode_ids=list(plan.episode_ids),
                       source_video_size=plan.source_video_size)
    rel = replace(info, paths={k: p.relative_to(root) for k, p in paths.items()})
    (root / "dataset_info.json").write_text(rel.to_json())
    return info
