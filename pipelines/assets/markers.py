"""Marker assets: ``tag_detections`` (ArUco per frame, fisheye PnP) and ``gripper_calibration``
(per-gripper width range, and the width of every demo frame)."""

import pyarrow as pa
import pyarrow.parquet as pq
from dagster import AssetExecutionContext, Failure, MetadataValue, Output, asset

from pipelines.metadata import markdown_counts, picture, table_metadata
from pipelines.partitions import scenes_partitions
from pipelines.resources import UmiData
from umi_ops import names
from umi_ops.artifacts import artifact_path


@asset(partitions_def=scenes_partitions, group_name="markers", io_manager_key="parquet_io")
def tag_detections(
    context: AssetExecutionContext, umi: UmiData, video_timestamps: dict[str, pa.Table], camera_calibration: pa.Table
) -> Output[pa.Table]:
    """Finger and table tags of every frame (mapping video: every 3rd), corners and pose in the camera frame, with
    the camera model SLAM uses too (the scene's own calibration when ``camera_calibration`` has one)."""
    from umi_ops.markers.stage import detect_scene
    from umi_ops.slam.stage import calibrated_camera

    intrinsics, _ = calibrated_camera(camera_calibration)

    scene = context.partition_key

    def progress(video_id: str, done: int, total: int) -> None:
        context.log.info(f"{scene}: tags of {video_id} ({done}/{total} videos)")

    table = detect_scene(umi.scene_dir(scene), video_timestamps["videos"], progress=progress, intrinsics=intrinsics,
                         **umi.workers_kw())
    ids = table.column("tag_id").to_pylist()
    per_tag = sorted({i: ids.count(i) for i in set(ids)}.items())
    return Output(table, metadata={
        "intrinsics": "the scene's own calibration (camera_calibration)" if intrinsics is not None
        else "the scene's camera_intrinsics.json, else UMI's HERO9 calibration",
        **table_metadata("tag_detections", table),
        "dagster/row_count": table.num_rows,
        "summary": markdown_counts(f"scene {scene}: tag detections", [(str(i), str(n)) for i, n in per_tag],
                                   ("tag id", "detections")),
    })


@asset(partitions_def=scenes_partitions, group_name="markers", io_manager_key="parquet_io")
def gripper_calibration(
    context: AssetExecutionContext, umi: UmiData, video_timestamps: dict[str, pa.Table], tag_detections: pa.Table
) -> Output[dict[str, pa.Table]]:
    """Per gripper: finger width range from its calibration video; the width of every demo frame."""
    from umi_ops.markers.stage import calibrate_scene, scene_marker_picture

    scene = context.partition_key
    earlier, sources = _declared_calibrations(umi, scene)
    out = calibrate_scene(scene, video_timestamps["videos"], tag_detections, video_timestamps["frames"],
                          earlier=earlier)
    cals = out["gripper_calibrations"]
    for r in cals.to_pylist():
        msg = (f"gripper {r['gripper_id']} (camera {r['camera_serial']}): {r['status']}, width "
               f"{r['min_width']}..{r['max_width']} m" + (f" ({r['reason']})" if r["reason"] else ""))
        (context.log.info if r["status"] == "ok" else context.log.warning)(msg)
    states = out["widths"].column("width_state").to_pylist()
    picture_path = scene_marker_picture(umi.path / "artifacts" / "pictures" / f"{scene}_markers.png",
                                        video_timestamps["videos"], tag_detections, out["widths"],
                                        title=f"scene {scene}: finger and table tags, demo widths")
    return Output(out, metadata={
        "scene": scene,
        "calibration_from": MetadataValue.json(sources),
        **picture("picture_preview", picture_path, umi.path),
        **table_metadata("gripper_calibrations", cals),
        **table_metadata("widths", out["widths"]),
        "dagster/row_count": cals.num_rows,
        "summary": markdown_counts(
            f"scene {scene}: demo frame widths", [(s, str(states.count(s))) for s in sorted(set(states))],
            ("state", "frames")),
    })


def _declared_calibrations(umi: UmiData, scene: str) -> tuple[pa.Table | None, list[str]]:
    """The gripper calibrations of the scenes ``scene``'s manifest names (``gripper_calibration_from``): the only
    other scenes a gripper without its own calibration video may borrow from, so a scene's widths depend on its
    declared inputs only, never on which scenes happened to run before."""
    from umi_ops.ingest.roles import ManifestError, calibration_sources

    try:
        sources = calibration_sources(umi.scene_dir(scene))
    except ManifestError as e:
        raise Failure(description=str(e)) from None
    tables = []
    for src in sources:
        path = artifact_path(umi.path, names.GRIPPER_CALIBRATION, src, "gripper_calibrations")
        if src == scene or not path.is_file():
            raise Failure(description=f"scene {scene}: its manifest.yaml borrows the gripper calibration of scene "
                                      f"{src!r}, which has none ({path} is missing): materialize "
                                      f"gripper_calibration for {src!r} first, or correct gripper_calibration_from")
        tables.append(pq.read_table(path))
    return (pa.concat_tables(tables) if tables else None), sources
