"""Where data lives (DESIGN.md section 3)."""

from __future__ import annotations

import os
from pathlib import Path

from dagster import ConfigurableResource


class UmiData(ConfigurableResource):  # type: ignore[misc]
    """The data root: ``root`` if set, else ``$UMI_DATA`` at run time, else ``./umi_data``."""

    root: str = ""

    @property
    def path(self) -> Path:
        return Path(self.root or os.environ.get("UMI_DATA", "umi_data"))

    def scene_dir(self, scene: str) -> Path:
        return self.path / "sessions" / scene

    def artifact_path(self, asset: str, scene: str, suffix: str = ".parquet") -> Path:
        return self.path / "artifacts" / asset / f"{scene}{suffix}"
