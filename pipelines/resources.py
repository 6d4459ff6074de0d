"""Where data lives (docs/DESIGN.md section 3)."""

from __future__ import annotations

from pathlib import Path

from dagster import ConfigurableResource

from umi_ops.artifacts import data_root


class UmiData(ConfigurableResource):  # type: ignore[misc]
    """The data root: ``root`` if set, else ``$UMI_DATA`` at run time, else ``./umi_data``; and ``workers``, the
    processes a stage may run at once for this run (0: the library's default; a queued run gets the machine's
    cores divided by the runs the queue runs at once, so concurrent runs do not oversubscribe the cores)."""

    root: str = ""
    workers: int = 0

    def workers_kw(self) -> dict[str, int]:
        """``{"workers": workers}`` for a stage's call when set, else nothing (the stage's own default)."""
        return {"workers": self.workers} if self.workers > 0 else {}

    @property
    def path(self) -> Path:
        return data_root(self.root)

    def scene_dir(self, scene: str) -> Path:
        return self.path / "sessions" / scene

    def proxy_dir(self, scene: str) -> Path:
        """Where ingest writes the scene's working-resolution proxies (umi_ops.ingest.proxy)."""
        return self.path / "artifacts" / "proxies" / scene

    def artifact_path(self, asset: str, scene: str, suffix: str = ".parquet") -> Path:
        return self.path / "artifacts" / asset / f"{scene}{suffix}"
