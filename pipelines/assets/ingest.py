"""Ingest assets: ``raw_videos`` (the file registry of a scene)."""

import os
import tempfile

import pyarrow.parquet as pq
from dagster import AssetExecutionContext, MaterializeResult, MetadataValue, asset

from pipelines.partitions import scenes_partitions
from pipelines.resources import UmiData
from umi_ops.ingest.registry import scan_raw_videos


@asset(partitions_def=scenes_partitions, group_name="ingest")
def raw_videos(context: AssetExecutionContext, umi: UmiData) -> MaterializeResult:
    """File registry of one scene's raw videos: path, size, sha256, mtime (inputs are read-only)."""
    scene = context.partition_key
    table = scan_raw_videos(umi.scene_dir(scene))
    out = umi.artifact_path("raw_videos", scene)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", dir=out.parent)
    os.close(fd)
    pq.write_table(table, tmp)
    os.replace(tmp, out)
    n_err = sum(e is not None for e in table.column("error").to_pylist())
    context.log.info(f"{scene}: {table.num_rows} video files, {n_err} unreadable")
    return MaterializeResult(
        metadata={
            "path": MetadataValue.path(str(out)),
            "dagster/row_count": table.num_rows,
            "unreadable": n_err,
            "total_bytes": int(sum(table.column("size_bytes").to_pylist())),
        }
    )
