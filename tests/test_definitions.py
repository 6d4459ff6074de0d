"""The Dagster definitions load, and raw_videos materializes a real file registry for a scene."""

from __future__ import annotations

import hashlib

import pyarrow.parquet as pq
from dagster import DagsterInstance, materialize

from pipelines.assets.ingest import raw_videos
from pipelines.definitions import defs
from pipelines.io import ParquetIOManager
from pipelines.resources import UmiData


def test_definitions_load() -> None:
    keys = {k.to_user_string() for k in defs.resolve_asset_graph().get_all_asset_keys()}
    assert "raw_videos" in keys


def test_raw_videos_registry(tiny_session) -> None:
    root = tiny_session.scene_dir.parent.parent
    scene = tiny_session.scene_dir.name
    before = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in (tiny_session.scene_dir / "raw_videos").iterdir()}
    with DagsterInstance.ephemeral() as instance:
        instance.add_dynamic_partitions("scenes", [scene])
        result = materialize([raw_videos], instance=instance, partition_key=scene,
                             resources={"umi": UmiData(root=str(root)), "parquet_io": ParquetIOManager(root=str(root))})
        assert result.success
    t = pq.read_table(root / "artifacts" / "raw_videos" / f"{scene}.parquet").to_pydict()
    assert dict(zip(t["file_name"], t["sha256"], strict=True)) == before
    assert all(e is None for e in t["error"])
