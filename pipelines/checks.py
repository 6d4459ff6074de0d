"""Asset checks: what a person would look at first when a scene's ingest looks wrong."""

import warnings
from typing import Any

import pyarrow as pa
from dagster import AssetCheckExecutionContext, AssetCheckResult, AssetCheckSeverity, AssetIn, asset_check

from pipelines.assets.episodes import filtered_episodes
from pipelines.assets.ingest import raw_videos, video_timestamps
from pipelines.assets.slam import localized_trajectories, scene_map
from pipelines.partitions import scenes_partitions

# Checks are partitioned like their assets (one result per scene in the UI); Dagster 1.13 calls that a preview.
warnings.filterwarnings("ignore", message="Specifying a partitions_def on an AssetCheckSpec")


def _result(context: AssetCheckExecutionContext, passed: bool, metadata: dict[str, Any],
            severity: AssetCheckSeverity = AssetCheckSeverity.ERROR) -> AssetCheckResult:
    """The check's result, saying which scene it ran on (in the metadata and the description)."""
    scene = context.partition_key if context.has_partition_key else ""
    return AssetCheckResult(passed=passed, severity=severity, metadata={"scene": scene, **metadata},
                            description=f"scene {scene}: {'passed' if passed else 'FAILED'}")


@asset_check(partitions_def=scenes_partitions, asset=raw_videos,
             description="Every raw file could be read (hashes computed).")
def raw_videos_readable(context: AssetCheckExecutionContext, raw_videos: pa.Table) -> AssetCheckResult:
    bad = [r for r in raw_videos.to_pylist() if r["error"]]
    return _result(
        context, passed=not bad, severity=AssetCheckSeverity.WARN,
        metadata={"unreadable": len(bad), "first": bad[0]["error"] if bad else ""},
    )


@asset_check(
    partitions_def=scenes_partitions,
    asset=video_timestamps,
    additional_ins={"raw_videos": AssetIn(key=raw_videos.key)},
    description="One row per raw file, unique video ids, a reason on every failure.",
)
def videos_accounted_for(context: AssetCheckExecutionContext, raw_videos: pa.Table,
                         video_timestamps: dict[str, pa.Table]) -> AssetCheckResult:
    v = video_timestamps["videos"]
    ids = v.column("video_id").to_pylist()
    missing_reason = [r["file_name"] for r in v.to_pylist() if r["status"] != "ok" and not r["error"]]
    passed = v.num_rows == raw_videos.num_rows and len(set(ids)) == len(ids) and not missing_reason
    return _result(context, passed=passed, metadata={
        "raw_files": raw_videos.num_rows, "video_rows": v.num_rows, "without_reason": ", ".join(missing_reason),
    })


@asset_check(partitions_def=scenes_partitions, asset=video_timestamps,
             description="The scene has a mapping video and every ok video has frames.")
def scene_is_usable(context: AssetCheckExecutionContext, video_timestamps: dict[str, pa.Table]) -> AssetCheckResult:
    rows = [r for r in video_timestamps["videos"].to_pylist() if r["status"] == "ok"]
    mapping = [r for r in rows if r["role"] == "mapping"]
    no_frames = [r["file_name"] for r in rows if not r["n_frames"]]
    problems = []
    if not mapping:
        problems.append("no mapping video: the scene cannot be mapped")
    if no_frames:
        problems.append(f"videos without frames: {', '.join(no_frames)}")
    return _result(
        context, passed=not problems, severity=AssetCheckSeverity.ERROR,
        metadata={"problems": "; ".join(problems) or "none", "ok_videos": len(rows), "mapping_videos": len(mapping)},
    )


MAX_MAP_REPROJECTION_PX = 1.5
MAX_GRAVITY_ANGLE_DEG = 3.0
MIN_KEPT_FRACTION = 0.98


@asset_check(partitions_def=scenes_partitions, asset=scene_map,
             description=f"The map was built; mean reprojection error <= {MAX_MAP_REPROJECTION_PX} px.")
def map_reprojection_error(context: AssetCheckExecutionContext, scene_map: dict[str, pa.Table]) -> AssetCheckResult:
    s = scene_map["map_summary"].to_pylist()[0]
    err = s["reprojection_px"]
    passed = s["status"] == "ok" and err is not None and err <= MAX_MAP_REPROJECTION_PX
    return _result(context, passed=passed, severity=AssetCheckSeverity.ERROR, metadata={
        "status": s["status"], "reason": s["reason"] or "", "reprojection_px": float(err or -1)})


@asset_check(partitions_def=scenes_partitions, asset=scene_map,
             description=f"The table tag's z and measured gravity agree within {MAX_GRAVITY_ANGLE_DEG} deg.")
def map_gravity_angle(context: AssetCheckExecutionContext, scene_map: dict[str, pa.Table]) -> AssetCheckResult:
    s = scene_map["map_summary"].to_pylist()[0]
    angle = s["gravity_angle_deg"]
    return _result(
        context, passed=angle is not None and angle <= MAX_GRAVITY_ANGLE_DEG, severity=AssetCheckSeverity.WARN,
        metadata={"gravity_angle_deg": float(angle if angle is not None else -1),
                  "note": "no still keyframe to measure gravity" if angle is None else ""})


@asset_check(partitions_def=scenes_partitions, asset=localized_trajectories,
             description=f"At least {MIN_KEPT_FRACTION:.0%} of demo frames are tracked or bridged by the IMU.")
def frames_kept(context: AssetCheckExecutionContext, localized_trajectories: dict[str, pa.Table]) -> AssetCheckResult:
    states = localized_trajectories["trajectories"].column("state").to_pylist()
    kept = (states.count("tracked") + states.count("inertial")) / max(len(states), 1)
    worst = sorted(localized_trajectories["localization"].to_pylist(), key=lambda r: r["kept_fraction"])[:1]
    return _result(context, passed=bool(states) and kept >= MIN_KEPT_FRACTION, severity=AssetCheckSeverity.WARN,
                            metadata={"kept_fraction": kept, "frames": len(states),
                                      "worst_video": f"{worst[0]['file_name']}: {worst[0]['kept_fraction']:.1%}"
                                      if worst else ""})


@asset_check(partitions_def=scenes_partitions, asset=filtered_episodes,
             additional_ins={"video_timestamps": AssetIn(key=video_timestamps.key)},
             description="Every demo video appears in an episode row (valid, or with "
             "its reject reason); every rejected row states a reason.")
def demos_accounted_for(context: AssetCheckExecutionContext, video_timestamps: dict[str, pa.Table],
                        filtered_episodes: dict[str, pa.Table]) -> AssetCheckResult:
    demos = {r["video_id"] for r in video_timestamps["videos"].to_pylist() if r["role"] == "demo"}
    eps = filtered_episodes["episodes"].to_pylist()
    seen = {v for e in eps for v in e["video_ids"].split(",")}
    silent = [e["episode_id"] for e in eps if not e["valid"] and not e["reject_reason"]]
    missing = sorted(demos - seen)
    return _result(context, passed=not missing and not silent, severity=AssetCheckSeverity.ERROR, metadata={
        "demos": len(demos), "valid_episodes": sum(e["valid"] for e in eps),
        "missing_demos": ", ".join(missing), "rejected_without_reason": ", ".join(silent)})


CHECKS = [raw_videos_readable, videos_accounted_for, scene_is_usable, map_reprojection_error, map_gravity_angle,
          frames_kept, demos_accounted_for]
