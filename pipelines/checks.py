"""Asset checks: what a person would look at first when a scene's ingest looks wrong."""

import pyarrow as pa
from dagster import AssetCheckResult, AssetCheckSeverity, AssetIn, asset_check

from pipelines.assets.ingest import raw_videos, video_timestamps


@asset_check(asset=raw_videos, description="Every raw file could be read (hashes computed).")
def raw_videos_readable(raw_videos: pa.Table) -> AssetCheckResult:
    bad = [r for r in raw_videos.to_pylist() if r["error"]]
    return AssetCheckResult(
        passed=not bad, severity=AssetCheckSeverity.WARN,
        metadata={"unreadable": len(bad), "first": bad[0]["error"] if bad else ""},
    )


@asset_check(
    asset=video_timestamps,
    additional_ins={"raw_videos": AssetIn(key=raw_videos.key)},
    description="One row per raw file, unique video ids, a reason on every failure.",
)
def videos_accounted_for(raw_videos: pa.Table, video_timestamps: dict[str, pa.Table]) -> AssetCheckResult:
    v = video_timestamps["videos"]
    ids = v.column("video_id").to_pylist()
    missing_reason = [r["file_name"] for r in v.to_pylist() if r["status"] != "ok" and not r["error"]]
    passed = v.num_rows == raw_videos.num_rows and len(set(ids)) == len(ids) and not missing_reason
    return AssetCheckResult(passed=passed, metadata={
        "raw_files": raw_videos.num_rows, "video_rows": v.num_rows, "without_reason": ", ".join(missing_reason),
    })


@asset_check(asset=video_timestamps, description="The scene has a mapping video and every ok video has frames.")
def scene_is_usable(video_timestamps: dict[str, pa.Table]) -> AssetCheckResult:
    rows = [r for r in video_timestamps["videos"].to_pylist() if r["status"] == "ok"]
    mapping = [r for r in rows if r["role"] == "mapping"]
    no_frames = [r["file_name"] for r in rows if not r["n_frames"]]
    problems = []
    if not mapping:
        problems.append("no mapping video: the scene cannot be mapped")
    if no_frames:
        problems.append(f"videos without frames: {', '.join(no_frames)}")
    return AssetCheckResult(
        passed=not problems, severity=AssetCheckSeverity.ERROR,
        metadata={"problems": "; ".join(problems) or "none", "ok_videos": len(rows), "mapping_videos": len(mapping)},
    )


CHECKS = [raw_videos_readable, videos_accounted_for, scene_is_usable]
