"""Dagster definitions: scenes as dynamic partitions, one thin asset per stage.

Loaded by ``workspace.yaml`` (``dagster dev``) and by the tests.
"""

from __future__ import annotations

from dagster import Definitions

from pipelines.assets.ingest import raw_videos
from pipelines.partitions import scenes_partitions
from pipelines.resources import UmiData

defs = Definitions(assets=[raw_videos], resources={"umi": UmiData()})

__all__ = ["defs", "scenes_partitions"]
