"""``episode_catalog``: the DuckDB file with views over every scene's Parquet artifacts."""

from dagster import AssetExecutionContext, MaterializeResult, MetadataValue, asset

from pipelines.assets.episodes import filtered_episodes
from pipelines.assets.ingest import video_timestamps
from pipelines.assets.markers import gripper_calibration, tag_detections
from pipelines.resources import UmiData
from umi_ops.catalog import build_catalog


@asset(group_name="catalog", deps=[video_timestamps, tag_detections, gripper_calibration, filtered_episodes])
def episode_catalog(context: AssetExecutionContext, umi: UmiData) -> MaterializeResult:
    """Rebuild ``$UMI_DATA/catalog.duckdb`` (views only; one writer at a time under a file lock)."""
    info = build_catalog(umi.path)
    context.log.info(f"catalog {info.path}: " + ", ".join(f"{v} {n} rows" for v, n in info.views.items()))
    return MaterializeResult(metadata={
        "path": MetadataValue.path(str(info.path)),
        **{f"{v}/row_count": n for v, n in info.views.items()},
    })
