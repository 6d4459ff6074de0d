"""Parquet IO manager for ``pyarrow.Table`` outputs (or dicts of named tables), keyed by scene."""

from pathlib import Path

import pyarrow as pa
from dagster import ConfigurableIOManager, InputContext, OutputContext

from pipelines.metadata import relative_path
from umi_ops.artifacts import data_root, read_artifact, write_artifact


class ParquetIOManager(ConfigurableIOManager):  # type: ignore[misc]
    """``$UMI_DATA/artifacts/<asset>/<scene>.parquet``, or ``<asset>/<scene>/<table>.parquet``."""

    root: str = ""

    def _root(self) -> Path:
        return data_root(self.root)

    def handle_output(self, context: OutputContext, obj: pa.Table | dict[str, pa.Table]) -> None:
        asset = context.asset_key.to_python_identifier()
        root = self._root()
        paths = write_artifact(root, asset, context.partition_key, obj)
        context.add_output_metadata({"paths": [relative_path(p, root) for p in paths]})  # under $UMI_DATA

    def load_input(self, context: InputContext) -> pa.Table | dict[str, pa.Table]:
        asset = context.asset_key.to_python_identifier()
        return read_artifact(self._root(), asset, context.partition_key)
