"""SLAM assets: ``scene_map`` (metric map from the mapping video) and ``localized_trajectories``
(every demo frame in the map's world frame, visual-inertial)."""

from collections.abc import Iterator
from typing import TYPE_CHECKING

import pyarrow as pa
from dagster import AssetCheckResult, AssetExecutionContext, MetadataValue, Output, asset

from pipelines import checks
from pipelines.metadata import markdown_counts, picture, relative_path, table_metadata
from pipelines.partitions import CRITICAL_PATH, scenes_partitions
from pipelines.resources import UmiData
from umi_ops import names

if TYPE_CHECKING:
    from umi_ops.slam.stage import SlamConfig


@asset(partitions_def=scenes_partitions, group_name="slam", io_manager_key="parquet_io", op_tags=CRITICAL_PATH)
def camera_calibration(context: AssetExecutionContext, umi: UmiData, raw_videos: pa.Table) -> Output[pa.Table]:
    """The scene camera's intrinsics and IMU rotation from a board video in ``<scene>/calibration/``
    (``umi calibrate-camera``), when there is one; otherwise the scene's ``camera_intrinsics.json`` is used."""
    from umi_ops.slam.stage import calibrate_scene_camera

    scene = context.partition_key
    table = calibrate_scene_camera(scene, umi.scene_dir(scene), umi.path / "artifacts" / "camera_calibration" / scene)
    r = table.to_pylist()[0]
    (context.log.warning if r["status"] == "failed" else context.log.info)(
        f"{scene}: camera calibration {r['status']}" + (f": {r['reason']}" if r["reason"] else ""))
    return Output(table, metadata={"status": r["status"], "reason": r["reason"] or "",
                                   "rms_px": float(r["rms_px"] or -1)})


def _slam_config(camera_calibration: pa.Table, umi: UmiData) -> "SlamConfig":
    from umi_ops.slam.stage import SlamConfig, calibrated_camera

    intr, folder = calibrated_camera(camera_calibration)
    return SlamConfig(intrinsics=intr, calibration_dir=folder, **umi.workers_kw())


@asset(partitions_def=scenes_partitions, group_name="slam", io_manager_key="parquet_io", op_tags=CRITICAL_PATH,
       check_specs=checks.specs("scene_map"))
def scene_map(
    context: AssetExecutionContext, umi: UmiData, video_timestamps: dict[str, pa.Table], camera_calibration: pa.Table
) -> Iterator[Output[dict[str, pa.Table]] | AssetCheckResult]:
    """COLMAP map of the scene from its mapping video, in the table tag's metric world frame."""
    from umi_ops.slam.stage import map_scene

    scene = context.partition_key
    map_dir = umi.path / "artifacts" / "scene_map" / scene / "map"
    tmp = umi.path / "tmp"
    tmp.mkdir(parents=True, exist_ok=True)
    vt = video_timestamps
    out = map_scene(scene, umi.scene_dir(scene), vt["videos"], vt["frames"], vt["imu"], map_dir, work_root=tmp,
                    config=_slam_config(camera_calibration, umi), progress=lambda m: context.log.info(f"{scene}: {m}"))
    s = out["map_summary"].to_pylist()[0]
    if s["status"] != "ok":
        context.log.error(f"{scene}: mapping failed: {s['reason']}")
    else:
        context.log.info(f"{scene}: map with {s['n_registered']}/{s['n_keyframes']} keyframes, {s['n_points']} points, "
                         f"{s['reprojection_px']:.2f} px, gravity angle {s['gravity_angle_deg']}")
    facts = [(k, str(s[k])) for k in ("status", "reason", "n_keyframes", "n_registered", "n_points", "reprojection_px",
                                      "tag_views", "tag_reprojection_px", "gravity_angle_deg")]
    yield Output(out, metadata={
        **table_metadata("map_summary", out["map_summary"]),
        **table_metadata("keyframes", out["keyframes"]),
        "status": s["status"], "reason": s["reason"] or "",
        "map_dir": MetadataValue.path(relative_path(map_dir, umi.path)),
        "summary": markdown_counts(f"scene {scene}: map", facts, ("fact", "value")),
    })
    yield from checks.results("scene_map", scene, scene_map=out)


@asset(partitions_def=scenes_partitions, group_name="slam", io_manager_key="parquet_io", op_tags=CRITICAL_PATH,
       check_specs=checks.specs("localized_trajectories"))
def localized_trajectories(
    context: AssetExecutionContext, umi: UmiData, video_timestamps: dict[str, pa.Table],
    scene_map: dict[str, pa.Table], camera_calibration: pa.Table,
) -> Iterator[Output[dict[str, pa.Table]] | AssetCheckResult]:
    """Every demo frame's camera and TCP pose in the world frame, with its state (tracked/inertial/lost)."""
    from umi_ops.slam.stage import localize_scene, scene_pictures

    scene = context.partition_key
    vt = video_timestamps
    folder = umi.path / "artifacts" / names.LOCALIZED_TRAJECTORIES / scene
    out = localize_scene(scene, umi.scene_dir(scene), vt["videos"], vt["frames"], vt["imu"], scene_map["map_summary"],
                         folder / "camera_trajectories", config=_slam_config(camera_calibration, umi),
                         progress=lambda v, d, n: context.log.info(f"{scene}: localized {v} ({d}/{n} videos)"))
    loc = out["localization"]
    for r in loc.to_pylist():
        msg = (f"{r['file_name']}: {r['tracked']} tracked, {r['inertial']} inertial, {r['lost']} lost "
               f"({r['kept_fraction']:.1%} kept)" + (f" - {r['reason']}" if r["reason"] else ""))
        (context.log.info if r["status"] == "ok" else context.log.warning)(msg)
    pictures = scene_pictures(scene, umi.scene_dir(scene), umi.path / "artifacts" / "pictures", vt["videos"],
                              scene_map, out["trajectories"])
    states = out["trajectories"].column("state").to_pylist()
    meta = {
        **table_metadata("trajectories", out["trajectories"]),
        **table_metadata("localization", loc),
        "dagster/row_count": out["trajectories"].num_rows,
        "kept_fraction": (states.count("tracked") + states.count("inertial")) / max(len(states), 1),
        "summary": markdown_counts(f"scene {scene}: demo frames", [(s, str(states.count(s))) for s in
                                   ("tracked", "inertial", "lost")], ("state", "frames")),
    }
    for name, p in pictures.items():
        meta.update(picture(f"{name}_preview", p, umi.path))
    yield Output(out, metadata=meta)
    yield from checks.results("localized_trajectories", scene, localized_trajectories=out)
