"""The per-scene marker stage: tag detections of every video, gripper calibrations, widths.

What the Dagster assets ``tag_detections`` and ``gripper_calibration`` call (one function
each). Videos are processed in parallel (one process per video, ``workers`` at a time).
Tags are searched for at about :data:`TAG_FPS` frames a second (:func:`tag_stride`): every other frame of a
29.97 fps video, every 4th at 59.94 fps (the widths of the frames between are interpolated in time,
``width_state`` ``interpolated``); the mapping video at :data:`MAPPING_TAG_FPS` (its tags only serve the map's
scale and the gravity check).
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc

from umi_ops.camera.fisheye import UMI_HERO9_2_7K, FisheyeIntrinsics
from umi_ops.config import TagConfig
from umi_ops.ingest.proxy import work_source, work_step, work_stride
from umi_ops.ingest.roles import CALIB_MIN_CYCLES, calibration_near_misses
from umi_ops.markers.detect import TAG_DETECTIONS_SCHEMA, detect_video
from umi_ops.markers.width import (
    GRIPPER_WIDTHS_SCHEMA,
    MAX_GAP_S,
    GripperCalibration,
    calibrate_gripper,
    gripper_calibrations_table,
    widths_for_video,
)
from umi_ops.numeric import rate_stride

#: Frames a second searched for tags in a demo or calibration video (every 4th frame at 59.94 fps, every 2nd at
#: 29.97). Measured against 30 (``gripper_widths`` against ground truth, measured and interpolated frames alike):
#: HERO9 session 1.22 -> 1.22 mm, default session 0.95 -> 0.92 mm, for 43 % less CPU in the tag search.
TAG_FPS = 15.0
#: ... in a mapping video (every 3rd frame at 29.97 fps).
MAPPING_TAG_FPS = 10.0


def tag_stride(fps: float | None, role: str | None) -> int:
    """Every how many frames tags are searched for in a video of ``fps`` and ``role``."""
    rate = MAPPING_TAG_FPS if role == "mapping" else TAG_FPS
    return rate_stride(fps or 29.97, rate)
USABLE = ("ok", "rejected")  # rejected videos (e.g. an unpaired bimanual demo) still get tags


def scene_intrinsics(scene_dir: Path, width: int, height: int,
                     calibrated: FisheyeIntrinsics | None = None) -> tuple[FisheyeIntrinsics, str]:
    """The camera model of a scene's videos, and where it came from: the scene's own calibration
    (``calibrated``, the ``camera_calibration`` asset's fit) if given, else its ``camera_intrinsics.json``, else
    UMI's HERO9 calibration; scaled to ``width`` x ``height``. The one resolution that tag detection and SLAM
    share, so both see the same camera."""
    path = Path(scene_dir) / "camera_intrinsics.json"
    if calibrated is not None:
        intr, src = calibrated, "the scene's own calibration (camera_calibration)"
    elif path.exists():
        intr = FisheyeIntrinsics.load(path)
        src = str(path)
    else:
        intr, src = UMI_HERO9_2_7K, "UMI's HERO9 + Max Lens Mod calibration (no camera_intrinsics.json)"
    if (intr.width, intr.height) != (width, height):
        intr = intr.scaled(width, height)
        src += f", scaled to {width}x{height}"
    return intr, src


def _detect_one(path: str, video_id: str, intr: FisheyeIntrinsics, tags: TagConfig, stride: int,
                step: int = 1) -> pa.Table:
    return detect_video(path, intr, tags, video_id=video_id, stride=stride, step=step)


#: how much the tag search's worker processes yield the CPU (``os.nice``): the tag search is off the scene's
#: critical path (ingest, map, localization, episodes), so where it runs beside the map (``umi run --executor
#: multiprocess``) it takes the cores the map leaves idle (its single-threaded global SfM) instead of sharing them
#: while the map uses both. Alone on the machine it runs at full speed all the same.
WORKER_NICENESS = 10


def _yield_cpu() -> None:
    try:
        os.nice(WORKER_NICENESS)
    except OSError:  # not allowed here: run at the usual priority
        pass


def detect_scene(
    scene_dir: Path,
    videos: pa.Table,
    *,
    tags: TagConfig | None = None,
    workers: int = 2,
    progress: Callable[[str, int, int], None] | None = None,
    intrinsics: FisheyeIntrinsics | None = None,
) -> pa.Table:
    """Tag detections of every usable video of the scene (:data:`TAG_DETECTIONS_SCHEMA`), sorted; the camera
    model from :func:`scene_intrinsics` (``intrinsics``: the scene's own calibration, if it has one)."""
    tags = tags or TagConfig()
    rows = [r for r in videos.to_pylist() if r["status"] in USABLE and r["n_frames"]]
    # the longest videos first, so that no worker is left with a long one at the end (the table is sorted below)
    rows.sort(key=lambda r: -int(r["n_frames"]))
    jobs = []
    for r in rows:
        path, w, h = work_source(r)
        intr, _ = scene_intrinsics(scene_dir, w, h, intrinsics)
        step = work_step(r)
        jobs.append((str(path), str(r["video_id"]), intr, tags, work_stride(tag_stride(r["fps"], r["role"]), step), step))
    tables: list[pa.Table] = []
    if workers <= 1 or len(jobs) <= 1:
        for k, j in enumerate(jobs):
            tables.append(_detect_one(*j))
            if progress:
                progress(j[1], k + 1, len(jobs))
    else:
        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_yield_cpu) as ex:
            futures = [ex.submit(_detect_one, *j) for j in jobs]
            for k, (j, f) in enumerate(zip(jobs, futures, strict=True)):
                tables.append(f.result())
                if progress:
                    progress(j[1], k + 1, len(jobs))
    if not tables:
        return TAG_DETECTIONS_SCHEMA.empty_table()
    out = pa.concat_tables([t.cast(TAG_DETECTIONS_SCHEMA) for t in tables])
    return out.sort_by([("video_id", "ascending"), ("frame_idx", "ascending"), ("tag_id", "ascending")])


def _video_rows(t: pa.Table, video_id: str) -> pa.Table:
    return t.filter(pc.equal(t["video_id"], video_id))


def calibrate_scene(
    scene: str,
    videos: pa.Table,
    detections: pa.Table,
    frames: pa.Table,
    *,
    tags: TagConfig | None = None,
    earlier: pa.Table | None = None,
    max_gap_s: float = MAX_GAP_S,
) -> dict[str, pa.Table]:
    """``gripper_calibrations`` (one row per gripper seen in the scene) and ``widths`` (per demo frame).

    A gripper without a usable calibration video in this scene falls back to the newest ok
    calibration of the same gripper (same finger tag ids) in ``earlier`` (the ``gripper_calibrations`` rows of
    the scenes the manifest declares, ``gripper_calibration_from``), saying so in ``reason``; without one its
    demo widths are ``unknown``, never invented.
    """
    tags = tags or TagConfig()
    rows = [r for r in videos.to_pylist() if r["status"] in USABLE and r["gripper_id"] is not None]
    grippers = sorted({int(r["gripper_id"]) for r in rows})
    cals: dict[int, GripperCalibration] = {}
    for g in grippers:
        if g >= len(tags.finger_tag_ids):
            continue
        tag_ids = tags.finger_tag_ids[g]
        calib_videos = [r for r in rows if r["role"] == "gripper_calibration" and int(r["gripper_id"]) == g]
        attempts = [
            calibrate_gripper(_video_rows(detections, r["video_id"]), tag_ids, r["camera_serial"], scene=scene,
                              gripper_id=g, tags=tags)
            for r in calib_videos
        ]
        good = [c for c in attempts if c.ok]
        if good:
            cals[g] = max(good, key=lambda c: c.n_frames)
            continue
        why = "; ".join(c.reason or "" for c in attempts) or f"no gripper calibration video of gripper {g}"
        misses = calibration_near_misses(rows, g)
        if misses and not attempts:
            why += (f" ({'; '.join(misses)}): record one working the fingers fully open and closed at least "
                    f"{CALIB_MIN_CYCLES} times")
        fallback = _earlier_calibration(earlier, scene, g, tag_ids)
        if fallback is not None:
            cals[g] = replace(fallback, scene=scene, reason=f"{why}; using the calibration of scene "
                                                          f"{fallback.scene} (same finger tags {tag_ids})")
        else:
            if earlier is None:
                why += ("; or name a scene whose calibration of this gripper to use in manifest.yaml "
                        "(gripper_calibration_from)")
            serial = next((r["camera_serial"] for r in rows if int(r["gripper_id"]) == g), None)
            cals[g] = GripperCalibration(scene, g, serial, None, tag_ids[0], tag_ids[1], None, None, None, None,
                                         None, None, 0, "error", why)
    widths = []
    for r in rows:
        if r["role"] != "demo":
            continue
        cal = cals.get(int(r["gripper_id"]))
        if cal is None:
            continue
        widths.append(widths_for_video(_video_rows(detections, r["video_id"]), _video_rows(frames, r["video_id"]),
                                       cal, video_id=r["video_id"], max_gap_s=max_gap_s))
    w = pa.concat_tables([t.cast(GRIPPER_WIDTHS_SCHEMA) for t in widths]) if widths else \
        GRIPPER_WIDTHS_SCHEMA.empty_table()
    return {"gripper_calibrations": gripper_calibrations_table(list(cals.values())), "widths": w}


def _earlier_calibration(earlier: pa.Table | None, scene: str, gripper: int,
                         tag_ids: tuple[int, int]) -> GripperCalibration | None:
    if earlier is None or earlier.num_rows == 0:
        return None
    cands = [r for r in earlier.to_pylist() if r["scene"] != scene and r["status"] == "ok"
             and int(r["gripper_id"]) == gripper and (r["left_tag_id"], r["right_tag_id"]) == tag_ids]
    if not cands:
        return None
    best = max(cands, key=lambda r: r["scene"])  # scene names sort by date in UMI's naming
    return GripperCalibration(**{k: best[k] for k in GripperCalibration.__dataclass_fields__})


def scene_marker_picture(
    out_path: Path, videos: pa.Table, detections: pa.Table, widths: pa.Table, title: str = ""
) -> Path:
    """A PNG per scene: a frame of each role with the detected tags drawn, and width over time of the demos."""
    from umi_ops.markers.pictures import sample_frames, scene_picture

    samples = []
    by_role: dict[str, dict[str, object]] = {}
    for r in videos.to_pylist():
        if r["status"] in USABLE and r["n_frames"] and r["role"] not in by_role:
            by_role[str(r["role"])] = r
    for role in ("mapping", "gripper_calibration", "demo"):
        r = by_role.get(role)
        if r is not None:
            samples += sample_frames(work_source(r)[0], _video_rows(detections, str(r["video_id"])), n=1,
                                     label=f"{r['file_name']} ({role})", step=work_step(r))
    demo_ids = sorted(set(widths.column("video_id").to_pylist()))
    return scene_picture(out_path, samples, [_video_rows(widths, v) for v in demo_ids], title=title)
