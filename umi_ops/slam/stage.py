"""The per-scene SLAM stage: what the Dagster assets ``scene_map`` and ``localized_trajectories`` call.

- :func:`map_scene` builds the scene's map from its mapping video(s) and returns a one-row
  ``map_summary`` (``status`` ``ok`` or ``failed`` with the ``reason``) and a ``keyframes`` table.
  The map itself (COLMAP model, keyframe features, intrinsics) goes to ``map_dir``.
- :func:`localize_scene` localizes every demo video in that map (one process per video,
  ``workers`` at a time) and returns ``trajectories`` (one row per demo frame, docs/DESIGN.md
  section 5) and ``localization`` (one row per demo video: counts per state, status, reason).
  Each video's trajectory is also written in UMI's ``camera_trajectory.csv`` layout.
"""

from __future__ import annotations

import io
import json
import logging
import multiprocessing as mp
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from numpy.typing import NDArray

from umi_ops import se3
from umi_ops.artifacts import write_text_atomic
from umi_ops.camera.fisheye import FisheyeIntrinsics
from umi_ops.config import GripperGeometry, TagConfig
from umi_ops.ingest.proxy import work_source, work_step, work_stride
from umi_ops.ingest.roles import no_mapping_reason
from umi_ops.markers.stage import scene_intrinsics
from umi_ops.slam.features import SiftExtractor, image_mask, iter_frames, learn_static_mask
from umi_ops.slam.localize import (
    LocalizeOptions,
    MapIndex,
    VisualPose,
    localize_frames,
    rolling_shutter_correction,
)
from umi_ops.slam.mapping import MapOptions, MappingError, SceneMap, build_map, load_map
from umi_ops.slam.smoother import SmoothOptions, smooth_video

__all__ = [
    "KEYFRAMES_SCHEMA",
    "LOCALIZATION_SCHEMA",
    "MAP_SUMMARY_SCHEMA",
    "TRAJECTORIES_SCHEMA",
    "SlamConfig",
    "load_slam_mask",
    "localize_scene",
    "map_scene",
    "scene_pictures",
    "umi_camera_trajectory_csv",
]

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]

MAP_SUMMARY_SCHEMA = pa.schema([
    pa.field("scene", pa.string(), nullable=False),
    pa.field("status", pa.string(), nullable=False),  # ok | failed
    pa.field("reason", pa.string()),
    pa.field("mapping_videos", pa.string()),
    pa.field("n_keyframes", pa.int32()),
    pa.field("n_registered", pa.int32()),
    pa.field("n_points", pa.int32()),
    pa.field("reprojection_px", pa.float64()),
    pa.field("scale_m_per_unit", pa.float64()),
    pa.field("tag_views", pa.int32()),
    pa.field("tag_reprojection_px", pa.float64()),
    pa.field("scale_confidence", pa.float64()),  # 1 - relative scale uncertainty from the tag fit
    pa.field("gravity_angle_deg", pa.float64()),
    pa.field("map_dir", pa.string()),
])

KEYFRAMES_SCHEMA = pa.schema([
    pa.field("scene", pa.string(), nullable=False),
    pa.field("name", pa.string(), nullable=False),
    pa.field("video_id", pa.string(), nullable=False),
    pa.field("frame_idx", pa.int32(), nullable=False),
    pa.field("registered", pa.bool_(), nullable=False),
    pa.field("n_points", pa.int32(), nullable=False),
    pa.field("sees_tag", pa.bool_(), nullable=False),
    *[pa.field(c, pa.float64()) for c in se3.pose_column_names("cam")],
])

TRAJECTORIES_SCHEMA = pa.schema([
    pa.field("scene", pa.string(), nullable=False),
    pa.field("video_id", pa.string(), nullable=False),
    pa.field("gripper_id", pa.int32()),
    pa.field("frame_idx", pa.int32(), nullable=False),
    pa.field("t_ns", pa.int64(), nullable=False),
    pa.field("state", pa.string(), nullable=False),  # tracked | inertial | lost
    *[pa.field(c, pa.float64()) for c in se3.pose_column_names("tcp")],
    *[pa.field(c, pa.float64()) for c in se3.pose_column_names("cam")],
    pa.field("n_inliers", pa.int32(), nullable=False),
    pa.field("reproj_px", pa.float32()),
])

LOCALIZATION_SCHEMA = pa.schema([
    pa.field("scene", pa.string(), nullable=False),
    pa.field("video_id", pa.string(), nullable=False),
    pa.field("file_name", pa.string()),
    pa.field("gripper_id", pa.int32()),
    pa.field("status", pa.string(), nullable=False),  # ok | failed
    pa.field("reason", pa.string()),
    pa.field("n_frames", pa.int32(), nullable=False),
    pa.field("tracked", pa.int32(), nullable=False),
    pa.field("inertial", pa.int32(), nullable=False),
    pa.field("lost", pa.int32(), nullable=False),
    pa.field("kept_fraction", pa.float64(), nullable=False),
    pa.field("visual_outliers", pa.int32(), nullable=False),
    pa.field("csv_path", pa.string()),
])

#: ORB-SLAM3 tracking states as UMI's camera_trajectory.csv carries them.
UMI_STATE = {"tracked": 2, "inertial": 3, "lost": 4}


@dataclass(frozen=True)
class SlamConfig:
    tags: TagConfig = field(default_factory=TagConfig)
    gripper: GripperGeometry = field(default_factory=GripperGeometry)
    mapping: MapOptions = field(default_factory=MapOptions)
    localize: LocalizeOptions = field(default_factory=LocalizeOptions)
    smooth: SmoothOptions = field(default_factory=SmoothOptions)
    workers: int = 2
    extend_map_with_demos: bool = True  # add demo keyframes to the map (see build_map): 1.7 -> 1.2 mm
    intrinsics: FisheyeIntrinsics | None = None  # overrides the scene's camera_intrinsics.json
    calibration_dir: Path | None = None  # where imu_camera_alignment.json is looked for (default: the scene)
    rolling_shutter: bool = True  # turn each row's keypoints to the frame time by the gyro (videos.readout_ms)


MASK_NAMES = ("slam_mask.png", "masks/mask_slam_mask.png", "masks/slam_mask.png")
LEARNED_MASK = "slam_mask_learned.png"  # beside the map, when the scene has no mask file


def load_slam_mask(scene_dir: Path) -> tuple[NDArray[np.uint8] | None, str]:
    """The scene's SLAM mask (UMI convention: gripper and mirrors white) and where it came from."""
    for name in MASK_NAMES:
        p = Path(scene_dir) / name
        if p.exists():
            m = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            if m is None:
                raise ValueError(f"{p}: not a readable image")
            return np.asarray(m, dtype=np.uint8), str(p)
    return None, "none (only the fisheye image circle is used)"


IMU_ALIGNMENT = "imu_camera_alignment.json"


def load_imu_alignment(scene_dir: Path) -> tuple[FloatArray, int, str] | None:
    """A calibrated IMU-to-camera rotation for the scene's camera (``umi calibrate-camera``),
    as ``(R_fix, offset_ns, source)``: ``R_fix`` corrects the per-model axis mapping the
    ``imu`` table was written with (``w_cam = R_fix @ w_table``), ``offset_ns`` is subtracted
    from IMU times. None when the scene has no ``imu_camera_alignment.json``."""
    path = Path(scene_dir) / IMU_ALIGNMENT
    if not path.exists():
        return None
    d = json.loads(path.read_text())
    R = np.asarray(d["R_cam_imu"], dtype=np.float64).reshape(3, 3)
    nominal = np.asarray(d.get("R_cam_imu_nominal", np.eye(3).tolist()), dtype=np.float64).reshape(3, 3)
    return R @ nominal.T, round(float(d.get("time_offset_s", 0.0)) * 1e9), str(path)


def _imu_arrays(imu: pa.Table, video_id: str, alignment: tuple[FloatArray, int, str] | None
                ) -> tuple[NDArray[np.int64], FloatArray, FloatArray]:
    im = _rows_of(imu, video_id).sort_by("t_ns")
    t = im.column("t_ns").to_numpy().astype(np.int64)
    acc = np.column_stack([im.column(c).to_numpy() for c in ("ax", "ay", "az")]).reshape(-1, 3)
    gyr = np.column_stack([im.column(c).to_numpy() for c in ("gx", "gy", "gz")]).reshape(-1, 3)
    if alignment is not None:
        R, off, _ = alignment
        t, acc, gyr = t - off, acc @ R.T, gyr @ R.T
    return t, acc, gyr


def _rows_of(t: pa.Table, video_id: str) -> pa.Table:
    return t.filter(pc.field("video_id") == video_id)


def _accel_lookup(imu: pa.Table, frames: pa.Table, alignment: tuple[FloatArray, int, str] | None
                  ) -> Callable[[str, int], FloatArray | None]:
    """``accel_at(video_id, frame_idx)``: mean specific force over +-0.1 s when the camera is still."""
    cache: dict[str, tuple[NDArray[np.int64], FloatArray, FloatArray, dict[int, int]]] = {}

    def at(video_id: str, frame_idx: int) -> FloatArray | None:
        if video_id not in cache:
            fr = _rows_of(frames, video_id)
            t_imu, acc, gyr = _imu_arrays(imu, video_id, alignment)
            cache[video_id] = (
                t_imu, acc, gyr,
                dict(zip(fr.column("frame_idx").to_pylist(), fr.column("t_ns").to_pylist(), strict=True)),
            )
        t, a, g, ft = cache[video_id]
        if frame_idx not in ft or not len(t):
            return None
        sel = np.abs(t - ft[frame_idx]) <= 100_000_000
        if sel.sum() < 5:
            return None
        f = a[sel].mean(axis=0)
        still = np.linalg.norm(g[sel], axis=1).max() < 0.5 and abs(np.linalg.norm(f) - 9.81) < 0.5
        return f if still else None

    return at


def map_scene(
    scene: str,
    scene_dir: Path,
    videos: pa.Table,
    frames: pa.Table,
    imu: pa.Table,
    map_dir: Path,
    *,
    config: SlamConfig | None = None,
    work_root: Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, pa.Table]:
    """Map the scene from its ``ok`` mapping videos; ``map_summary`` says ``ok`` or why not."""
    cfg = config or SlamConfig()
    t_start = time.perf_counter()
    rows = [r for r in videos.to_pylist() if r["status"] == "ok" and r["role"] == "mapping" and r["n_frames"]]
    summary: dict[str, object] = {f.name: None for f in MAP_SUMMARY_SCHEMA}
    summary.update(scene=scene, status="failed", map_dir=str(map_dir),
                   mapping_videos=", ".join(r["file_name"] for r in rows))
    keyframes = KEYFRAMES_SCHEMA.empty_table()
    if not rows:
        summary["reason"] = no_mapping_reason(videos.to_pylist())
    else:
        _, w, h = work_source(rows[0])
        intr, _ = scene_intrinsics(scene_dir, w, h, cfg.intrinsics)
        excluded, _ = load_slam_mask(scene_dir)
        if excluded is None:  # no mask file: learn the gripper from pixels that never move
            cams = [r for r in videos.to_pylist() if r["status"] == "ok" and r["role"] in ("mapping", "demo")]
            excluded = learn_static_mask([work_source(r)[0] for r in cams], (h, w))
            map_dir.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(map_dir.parent / LEARNED_MASK), excluded)
        mask = image_mask(intr, excluded)
        ext = [(r["video_id"], work_source(r)[0], work_step(r)) for r in videos.to_pylist()
               if cfg.extend_map_with_demos and r["status"] == "ok" and r["role"] == "demo" and r["n_frames"]]
        try:
            accel_at = _accel_lookup(imu, frames, load_imu_alignment(cfg.calibration_dir or scene_dir))
            sm = build_map([(r["video_id"], work_source(r)[0], work_step(r)) for r in rows], intr, map_dir,
                           tags=cfg.tags, mask=mask, extension_videos=ext, accel_at=accel_at,
                           opts=replace(cfg.mapping, workers=cfg.workers), work_root=work_root, progress=progress)
        except MappingError as e:
            summary["reason"] = str(e)
        else:
            summary.update(
                status="ok", n_keyframes=len(sm.keyframes), n_registered=sm.n_registered, n_points=sm.n_points,
                reprojection_px=sm.mean_reprojection_px, scale_m_per_unit=sm.scale, tag_views=sm.tag_views,
                tag_reprojection_px=sm.tag_residual_px, scale_confidence=1.0 - sm.scale_spread,
                gravity_angle_deg=sm.gravity_angle_deg)
            keyframes = _keyframes_table(scene, sm)
    log.info("%s: mapping took %.1f s", scene, time.perf_counter() - t_start)
    return {"map_summary": pa.Table.from_pylist([summary], schema=MAP_SUMMARY_SCHEMA), "keyframes": keyframes}


def _keyframes_table(scene: str, sm: SceneMap) -> pa.Table:
    rec = sm.reconstruction
    names = {img.name: img for img in rec.images.values()}
    poses = np.array([sm.T_world_cam.get(k.name, np.full((4, 4), np.nan)) for k in sm.keyframes]).reshape(-1, 4, 4)
    cols: dict[str, object] = {
        "scene": [scene] * len(sm.keyframes),
        "name": [k.name for k in sm.keyframes],
        "video_id": [k.video_id for k in sm.keyframes],
        "frame_idx": [k.frame_idx for k in sm.keyframes],
        "registered": [k.name in sm.T_world_cam for k in sm.keyframes],
        "n_points": [int(names[k.name].num_points3D) if k.name in names and names[k.name].has_pose else 0
                     for k in sm.keyframes],
        "sees_tag": [k.tag_corners is not None for k in sm.keyframes],
    }
    for name, values in se3.pose_columns("cam", poses).items():
        cols[name] = pa.array(values, pa.float64(), mask=np.isnan(values))
    return pa.table(cols, schema=KEYFRAMES_SCHEMA)


@dataclass(frozen=True)
class _VideoJob:
    scene: str
    video_id: str
    file_name: str
    path: str
    gripper_id: int | None
    t_ns: NDArray[np.int64]
    imu_t_ns: NDArray[np.int64]
    accel: FloatArray
    gyro: FloatArray
    csv_path: str
    readout_s: float = 0.0  # rolling shutter (videos.readout_ms); 0: a global shutter
    fps: float = 0.0  # videos.fps (0: unknown, every frame is looked at)
    step: int = 1  # path holds every step-th frame of the recording (videos.work_step)


_MAPS: dict[str, tuple[int, SceneMap, MapIndex]] = {}


def _map_and_index(map_dir: str) -> tuple[SceneMap, MapIndex]:
    """The map at ``map_dir`` and its index, loaded once per worker process (a few seconds each) while the map's
    files stay the same."""
    stamp = (Path(map_dir) / "map.json").stat().st_mtime_ns
    hit = _MAPS.get(map_dir)
    if hit is None or hit[0] != stamp:
        sm = load_map(Path(map_dir))
        _MAPS.clear()
        _MAPS[map_dir] = hit = (stamp, sm, MapIndex(sm))
    return hit[1], hit[2]


def _localize_one(job: _VideoJob, map_dir: str, mask_excluded: NDArray[np.uint8] | None,
                  cfg: SlamConfig) -> tuple[pa.Table, dict[str, object]]:
    cv2.setNumThreads(1)
    sm, index = _map_and_index(map_dir)
    extractor = SiftExtractor(image_mask(sm.intrinsics, mask_excluded),
                              max_features=cfg.localize.max_features or cfg.mapping.max_features)
    n = len(job.t_ns)
    correct = None
    if cfg.rolling_shutter and job.readout_s > 0 and len(job.imu_t_ns) > 1:
        gyro_t = (job.imu_t_ns - job.imu_t_ns[0]).astype(np.float64)
        frame_t = (job.t_ns - job.imu_t_ns[0]).astype(np.float64)

        def omega_at(k: int) -> FloatArray | None:
            if not 0 <= k < len(frame_t):
                return None
            return np.array([np.interp(frame_t[k], gyro_t, job.gyro[:, i]) for i in range(3)])

        correct = rolling_shutter_correction(sm.intrinsics, job.readout_s, omega_at)
    stride = work_stride(cfg.localize.stride(job.fps), job.step)  # the recording's frames; the file has every step-th
    found = localize_frames(iter_frames(job.path, stride, job.step), sm, index, extractor,
                            cfg.localize.at_fps(job.fps / stride), correct=correct)
    reason = None
    vis: list[VisualPose | None] = [None] * n
    for v in found:
        if v.frame_idx < n:
            vis[v.frame_idx] = v
    looked_at = np.zeros(n, dtype=bool)
    looked_at[::stride] = True
    expected = int(looked_at.sum())
    if len(found) != expected:
        decoded = found[-1].frame_idx + 1 if found else 0
        reason = f"decoded {decoded} frames, the frames table has {n}"
    visual = [v.T_world_cam if v is not None else None for v in vis]
    res = smooth_video(job.t_ns, visual, job.imu_t_ns, job.accel, job.gyro, sm.gravity_world, cfg.smooth,
                       looked_at=looked_at if stride > 1 else None)
    T_cam = res.T_world_cam
    T_tcp = T_cam @ cfg.gripper.T_cam_tcp
    cols: dict[str, object] = {
        "scene": [job.scene] * n, "video_id": [job.video_id] * n, "gripper_id": [job.gripper_id] * n,
        "frame_idx": np.arange(n, dtype=np.int32), "t_ns": job.t_ns, "state": res.state,
    }
    lost = np.array([s == "lost" for s in res.state])
    for prefix, T in (("tcp", T_tcp), ("cam", T_cam)):
        for name, values in se3.pose_columns(prefix, np.where(lost[:, None, None], np.eye(4), T)).items():
            cols[name] = pa.array(values, pa.float64(), mask=lost)
    cols["n_inliers"] = np.array([v.n_inliers if v is not None else 0 for v in vis], dtype=np.int32)
    cols["reproj_px"] = pa.array([v.reproj_px if v is not None and np.isfinite(v.reproj_px) else None for v in vis],
                                 pa.float32())
    table = pa.table(cols, schema=TRAJECTORIES_SCHEMA)
    keyframes = np.array([bool(v.relocalized) if v is not None else False for v in vis])
    write_text_atomic(Path(job.csv_path), umi_camera_trajectory_csv(job.t_ns, res.state, T_cam, keyframes))
    counts = {s: res.state.count(s) for s in ("tracked", "inertial", "lost")}
    outliers = int(sum(1 for T in visual if T is not None) - res.visual_used.sum())
    row: dict[str, object] = {
        "scene": job.scene, "video_id": job.video_id, "file_name": job.file_name, "gripper_id": job.gripper_id,
        "status": "ok" if counts["tracked"] else "failed",
        "reason": reason if counts["tracked"] else (reason or "no frame could be localized in the map"),
        "n_frames": n, **counts, "kept_fraction": (counts["tracked"] + counts["inertial"]) / max(n, 1),
        "visual_outliers": outliers, "csv_path": job.csv_path,
    }
    return table, row


def umi_camera_trajectory_csv(t_ns: NDArray[np.int64], states: list[str], T_world_cam: FloatArray,
                              keyframes: NDArray[np.bool_]) -> str:
    """UMI's ``camera_trajectory.csv``: ``frame_idx,timestamp,state,is_lost,is_keyframe,x,y,z,q_x,q_y,q_z,q_w``.

    ``timestamp`` in seconds from the first frame; ``state`` as ORB-SLAM3 numbers it (2 OK,
    3 recently lost = bridged by the IMU, 4 lost); lost frames have empty pose fields."""
    buf = io.StringIO()
    buf.write("frame_idx,timestamp,state,is_lost,is_keyframe,x,y,z,q_x,q_y,q_z,q_w\n")
    t = (np.asarray(t_ns, dtype=np.int64) - int(t_ns[0])) * 1e-9 if len(t_ns) else np.zeros(0)
    for k, s in enumerate(states):
        lost = s == "lost"
        head = f"{k},{t[k]:.6f},{UMI_STATE[s]},{str(lost).lower()},{str(bool(keyframes[k])).lower()}"
        if lost:
            buf.write(head + ",,,,,,,\n")
            continue
        p = se3.to_pose7(T_world_cam[k])  # x y z qw qx qy qz
        buf.write(head + "," + ",".join(f"{v:.9f}" for v in (*p[:3], p[4], p[5], p[6], p[3])) + "\n")
    return buf.getvalue()


def localize_scene(
    scene: str,
    scene_dir: Path,
    videos: pa.Table,
    frames: pa.Table,
    imu: pa.Table,
    map_summary: pa.Table,
    csv_dir: Path,
    *,
    config: SlamConfig | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, pa.Table]:
    """Every ok demo video of the scene localized in its map (``trajectories``, ``localization``)."""
    cfg = config or SlamConfig()
    ms = map_summary.to_pylist()[0]
    demos = [r for r in videos.to_pylist() if r["status"] == "ok" and r["role"] == "demo" and r["n_frames"]]
    alignment = load_imu_alignment(cfg.calibration_dir or scene_dir)
    jobs: list[_VideoJob] = []
    for r in demos:
        fr = _rows_of(frames, r["video_id"]).sort_by("frame_idx")
        t_imu, acc, gyr = _imu_arrays(imu, r["video_id"], alignment)
        jobs.append(_VideoJob(
            scene, r["video_id"], r["file_name"], str(work_source(r)[0]),
            None if r["gripper_id"] is None else int(r["gripper_id"]),
            fr.column("t_ns").to_numpy().astype(np.int64), t_imu, acc, gyr,
            str(Path(csv_dir) / f"{Path(r['file_name']).stem}_camera_trajectory.csv"),
            float(r.get("readout_ms") or 0.0) / 1e3, float(r.get("fps") or 0.0), work_step(r),
        ))
    tables: list[pa.Table] = []
    rows: list[dict[str, object]] = []
    if ms["status"] != "ok":
        for j in jobs:
            t, row = _all_lost(j, f"the scene has no map: {str(ms['reason']).split(':')[0]} (scene_maps.reason says why)")
            tables.append(t)
            rows.append(row)
    else:
        excluded, _ = load_slam_mask(scene_dir)
        learned = Path(ms["map_dir"]).parent / LEARNED_MASK
        if excluded is None and learned.exists():
            excluded = np.asarray(cv2.imread(str(learned), cv2.IMREAD_GRAYSCALE), dtype=np.uint8)
        results: dict[str, tuple[pa.Table, dict[str, object]]] = {}
        if cfg.workers > 1 and len(jobs) > 1:
            with ProcessPoolExecutor(max_workers=cfg.workers, mp_context=mp.get_context("spawn")) as ex:
                # longest first, so that no worker is left with a long video at the end while the others idle
                futs = {ex.submit(_localize_one, j, ms["map_dir"], excluded, cfg): j
                        for j in sorted(jobs, key=lambda j: -len(j.t_ns))}
                for f, j in futs.items():
                    results[j.video_id] = _guarded(f.result, j)
                    if progress is not None:
                        progress(j.video_id, len(results), len(jobs))
        else:
            for j in jobs:
                results[j.video_id] = _guarded(partial(_localize_one, j, ms["map_dir"], excluded, cfg), j)
                if progress is not None:
                    progress(j.video_id, len(results), len(jobs))
        for j in jobs:
            t, row = results[j.video_id]
            tables.append(t)
            rows.append(row)
    traj = pa.concat_tables(tables) if tables else TRAJECTORIES_SCHEMA.empty_table()
    return {"trajectories": traj, "localization": pa.Table.from_pylist(rows, schema=LOCALIZATION_SCHEMA)}


def _guarded(call: Callable[[], tuple[pa.Table, dict[str, object]]], job: _VideoJob) -> tuple[pa.Table, dict[str, object]]:
    """A video that fails to localize becomes all-lost rows with the reason; the rest go on."""
    try:
        return call()
    except Exception as e:  # noqa: BLE001 - one bad video must not stop the scene
        log.warning("%s: localization failed: %s", job.file_name, e)
        return _all_lost(job, f"{job.file_name}: {type(e).__name__}: {e}")


def _all_lost(job: _VideoJob, reason: str) -> tuple[pa.Table, dict[str, object]]:
    n = len(job.t_ns)
    cols: dict[str, object] = {
        "scene": [job.scene] * n, "video_id": [job.video_id] * n, "gripper_id": [job.gripper_id] * n,
        "frame_idx": np.arange(n, dtype=np.int32), "t_ns": job.t_ns, "state": ["lost"] * n,
    }
    for name in se3.pose_column_names("tcp") + se3.pose_column_names("cam"):
        cols[name] = pa.nulls(n, pa.float64())
    cols["n_inliers"] = np.zeros(n, np.int32)
    cols["reproj_px"] = pa.nulls(n, pa.float32())
    row: dict[str, object] = {
        "scene": job.scene, "video_id": job.video_id, "file_name": job.file_name, "gripper_id": job.gripper_id,
        "status": "failed", "reason": reason, "n_frames": n, "tracked": 0, "inertial": 0, "lost": n,
        "kept_fraction": 0.0, "visual_outliers": 0, "csv_path": None,
    }
    return pa.table(cols, schema=TRAJECTORIES_SCHEMA), row


def scene_pictures(scene: str, scene_dir: Path, pictures_dir: Path, videos: pa.Table,
                   scene_map: dict[str, pa.Table], trajectories: pa.Table,
                   tags: TagConfig | None = None) -> dict[str, Path]:
    """``map``: the map from above with every TCP path; ``errors`` (virtual sessions only, from
    ``ground_truth/``): each video's error over time."""
    from umi_ops.slam.evaluate import trajectory_errors
    from umi_ops.slam.pictures import error_picture, map_picture

    tags = tags or TagConfig()
    out: dict[str, Path] = {}
    ms = scene_map["map_summary"].to_pylist()[0]
    points = np.zeros((0, 3))
    if ms["status"] == "ok":
        try:
            points = load_map(Path(ms["map_dir"])).points_xyz()
        except (FileNotFoundError, ValueError):
            points = np.zeros((0, 3))
    out["map"] = map_picture(pictures_dir / f"{scene}_map.png", points, scene_map["keyframes"], trajectories,
                             tags.table_tag_size, f"scene {scene}: map and demonstrations (top view)")
    errors = trajectory_errors(scene_dir, videos, trajectories)
    if errors:
        fps = [r["fps"] for r in videos.to_pylist() if r["role"] == "demo" and r["fps"]]
        out["errors"] = error_picture(pictures_dir / f"{scene}_slam_errors.png", errors,
                                      float(fps[0]) if fps else 30.0,
                                      f"scene {scene}: TCP error against ground truth (no alignment)")
    return out


CAMERA_CALIBRATION_SCHEMA = pa.schema([
    pa.field("scene", pa.string(), nullable=False),
    pa.field("status", pa.string(), nullable=False),  # ok | none | failed
    pa.field("reason", pa.string()),
    pa.field("source", pa.string()),
    pa.field("fx", pa.float64()), pa.field("fy", pa.float64()), pa.field("cx", pa.float64()), pa.field("cy", pa.float64()),
    pa.field("rms_px", pa.float64()),
    pa.field("n_views", pa.int32()),
    pa.field("imu_alignment", pa.bool_()),
    pa.field("out_dir", pa.string()),
])

CALIBRATION_FOLDER = "calibration"


def calibrate_scene_camera(scene: str, scene_dir: Path, out_dir: Path) -> pa.Table:
    """Calibrate the scene's camera from ``<scene>/calibration/`` when the user put a board video
    (or images) there with a ``board.yaml`` (``board: charuco|chessboard, squares: 7x5,
    square_size: 0.03, marker_size: 0.022, dictionary: DICT_4X4_50``). One row: ``ok`` with the
    fit, ``none`` (no such folder: the scene's intrinsics file is used) or ``failed`` and why."""
    import yaml

    from umi_ops.camera.calibrate import CalibrationError, board_from_options, calibrate_input

    row: dict[str, object] = {f.name: None for f in CAMERA_CALIBRATION_SCHEMA}
    row.update(scene=scene, status="none", out_dir=str(out_dir))
    folder = Path(scene_dir) / CALIBRATION_FOLDER
    spec_path = folder / "board.yaml"
    if not spec_path.exists():
        row["reason"] = f"no {CALIBRATION_FOLDER}/board.yaml in the scene: its camera_intrinsics.json is used"
        return pa.Table.from_pylist([row], schema=CAMERA_CALIBRATION_SCHEMA)
    try:
        spec = yaml.safe_load(spec_path.read_text()) or {}
        board = board_from_options(str(spec.get("board", "charuco")), str(spec.get("squares", "7x5")),
                                   float(spec.get("square_size", 0.03)), spec.get("marker_size"),
                                   str(spec.get("dictionary", "DICT_4X4_50")))
        videos = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".mp4", ".mov"))
        source = videos[0] if videos else folder
        cal = calibrate_input(source, board, out_dir)
    except (CalibrationError, ValueError, OSError, yaml.YAMLError) as e:
        row.update(status="failed", reason=f"{spec_path.parent}: {e}")
        return pa.Table.from_pylist([row], schema=CAMERA_CALIBRATION_SCHEMA)
    intr = cal.result.intrinsics
    row.update(status="ok", source=str(source), fx=intr.fx, fy=intr.fy, cx=intr.cx, cy=intr.cy,
               rms_px=float(cal.result.rms_px), n_views=len(cal.result.views), imu_alignment=cal.alignment is not None,
               reason=cal.alignment_note)
    return pa.Table.from_pylist([row], schema=CAMERA_CALIBRATION_SCHEMA)


def calibrated_camera(calibration: pa.Table | None) -> tuple[FisheyeIntrinsics | None, Path | None]:
    """The intrinsics and the folder (for ``imu_camera_alignment.json``) of an ``ok`` calibration row."""
    if calibration is None or not calibration.num_rows:
        return None, None
    r = calibration.to_pylist()[0]
    if r["status"] != "ok":
        return None, None
    out = Path(r["out_dir"])
    return FisheyeIntrinsics.load(out / "camera_intrinsics.json"), out
