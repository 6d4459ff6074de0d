"""Where data lives (docs/DESIGN.md section 3)."""

from __future__ import annotations

from pathlib import Path

from dagster import ConfigurableResource

from umi_ops.artifacts import data_root


class UmiData(ConfigurableResource):  # type: ignore[misc]
    """The data root: ``root`` if set, else ``$UMI_DATA`` at run time, else ``./umi_data``."""

    root: str = ""

    @property
    def path(self) -> Path:
        return data_root(self.root)

    def scene_dir(self, scene: str) -> Path:
        return self.path / "sessions" / scene

    def artifact_path(self, asset: str, scene: str, suffix: str = ".parquet") -> Path:
        return self.path / "artifacts" / asset / f"{scene}{suffix}"
