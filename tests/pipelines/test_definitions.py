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


def test_workspace_loads_with_the_dagster_cli(tmp_path) -> None:
    """What `dagster dev -w workspace.yaml` loads: the CLI validates the code location."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[2]
    dagster = Path(sys.executable).with_name("dagster")
    env = {**os.environ, "DAGSTER_HOME": str(tmp_path)}
    (tmp_path / "dagster.yaml").write_text("telemetry:\n  enabled: false\n")
    out = subprocess.run([str(dagster), "definitions", "validate", "-w", str(repo / "workspace.yaml")],
                         cwd=repo, env=env, capture_output=True, text=True, timeout=120, check=False)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "All code locations passed validation" in out.stderr + out.stdout


def test_definitions_hold_jobs_sensors_and_checks() -> None:
    assert {j.name for j in defs.resolve_all_job_defs()} >= {"scene_job", "catalog_job", "dataset_job", "training_job",
                                                               "evaluation_job"}
    assert {s.name for s in defs.sensors or []} == {"scene_folder_sensor", "catalog_after_scene_run",
                                                      "dataset_automation"}
    checks = {k.name for k in defs.resolve_asset_graph().asset_check_keys}
    assert checks == {"raw_videos_readable", "videos_accounted_for", "scene_is_usable", "map_reprojection_error",
                      "map_gravity_angle", "frames_kept", "demos_accounted_for"}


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
