"""Ingest assets: ``raw_videos`` (file registry) and ``video_timestamps`` (videos, frames, imu)."""

from collections import Counter
from collections.abc import Iterator

import pyarrow as pa
from dagster import AssetCheckResult, AssetExecutionContext, MetadataValue, Output, asset

from pipelines import checks
from pipelines.metadata import markdown_counts, table_metadata
from pipelines.partitions import CRITICAL_PATH, scenes_partitions
from pipelines.resources import UmiData
from umi_ops.ingest.registry import scan_raw_videos
from umi_ops.scenes import look

#: Metadata key of ``raw_videos``: the scene folder's signature (names, sizes, mtimes) when it was read; the
#: folder sensor compares it with the folder's now, so a scene ``umi run`` already processed is not re-run.
FOLDER_SIGNATURE = "folder_signature"


@asset(partitions_def=scenes_partitions, group_name="ingest", io_manager_key="parquet_io", op_tags=CRITICAL_PATH,
       check_specs=checks.specs("raw_videos"))
def raw_videos(context: AssetExecutionContext, umi: UmiData) -> Iterator[Output[pa.Table] | AssetCheckResult]:
    """File registry of one scene's raw videos: path, size, sha256, mtime (inputs are read-only)."""
    scene = context.partition_key
    signature = look(umi.path, scene).signature
    table = scan_raw_videos(umi.scene_dir(scene))
    n_err = sum(e is not None for e in table.column("error").to_pylist())
    context.log.info(f"{scene}: {table.num_rows} video files, {n_err} unreadable")
    yield Output(table, metadata={
        **table_metadata("raw_videos", table),
        "dagster/row_count": table.num_rows,
        "unreadable": n_err,
        "total_bytes": int(sum(table.column("size_bytes").to_pylist())),
        "scene": scene,
        FOLDER_SIGNATURE: signature or "",
    })
    yield from checks.results("raw_videos", scene, raw_videos=table)


@asset(partitions_def=scenes_partitions, group_name="ingest", io_manager_key="parquet_io", op_tags=CRITICAL_PATH,
       check_specs=checks.specs("video_timestamps"))
def video_timestamps(
    context: AssetExecutionContext, umi: UmiData, raw_videos: pa.Table
) -> Iterator[Output[dict[str, pa.Table]] | AssetCheckResult]:
    """Per video: camera serial/model, frame times, IMU in the camera frame, role, gripper, pairing."""
    from umi_ops.ingest.roles import load_manifest
    from umi_ops.ingest.videos import ingest_scene

    scene = context.partition_key
    scene_dir = umi.scene_dir(scene)
    step = max(1, raw_videos.num_rows // 10)

    def progress(done: int, total: int) -> None:
        if done == total or done % step == 0:
            context.log.info(f"{scene}: {done}/{total} videos read")

    result = ingest_scene(scene_dir, raw_videos, manifest=load_manifest(scene_dir), progress=progress,
                          proxy_dir=umi.proxy_dir(scene))
    videos = result.videos
    roles = Counter(zip(videos.column("role").to_pylist(), videos.column("status").to_pylist(), strict=True))
    for row in videos.to_pylist():
        if row["status"] != "ok":
            context.log.warning(f"{row['file_name']}: {row['status']}: {row['error']}")
    summary = markdown_counts(
        f"scene {scene}: {videos.num_rows} videos",
        [(str(r), s, str(n)) for (r, s), n in sorted(roles.items(), key=lambda kv: (str(kv[0][0]), kv[0][1]))],
        ("role", "status", "videos"),
    )
    out = {"videos": videos, "frames": result.frames, "imu": result.imu}
    yield Output(
        out,
        metadata={
            **table_metadata("videos", videos),
            **table_metadata("frames", result.frames),
            **table_metadata("imu", result.imu),
            "dagster/row_count": videos.num_rows,
            "summary": summary,
            "errors": MetadataValue.int(sum(s != "ok" for s in videos.column("status").to_pylist())),
        },
    )
    yield from checks.results("video_timestamps", scene, raw_videos=raw_videos, video_timestamps=out)
