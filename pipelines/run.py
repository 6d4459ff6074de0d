"""Materialize scenes through Dagster from Python or the CLI: the same jobs the UI and the sensor run."""

import os
from dataclasses import dataclass, field
from pathlib import Path

from dagster import DagsterInstance

from pipelines.partitions import scenes_partitions


@dataclass
class SceneRun:
    scene: str
    success: bool
    run_id: str
    failed_steps: list[str] = field(default_factory=list)
    failed_checks: list[str] = field(default_factory=list)


def instance_for(root: Path) -> DagsterInstance:
    """The persistent instance at ``$DAGSTER_HOME`` (default ``<root>/dagster_home``, created with telemetry off)."""
    home = Path(os.environ.get("DAGSTER_HOME") or Path(root).resolve() / "dagster_home")
    home.mkdir(parents=True, exist_ok=True)
    cfg = home / "dagster.yaml"
    if not cfg.exists():
        cfg.write_text("telemetry:\n  enabled: false\n")
    os.environ["DAGSTER_HOME"] = str(home)
    return DagsterInstance.get()


def materialize_scene(scene: str, instance: DagsterInstance) -> SceneRun:
    """Register ``scene`` as a partition if needed, run ``scene_job`` for it, then ``catalog_job``."""
    from pipelines.definitions import defs

    name = scenes_partitions.name or "scenes"
    if scene not in instance.get_dynamic_partitions(name):
        instance.add_dynamic_partitions(name, [scene])
    result = defs.resolve_job_def("scene_job").execute_in_process(
        instance=instance, partition_key=scene, raise_on_error=False
    )
    failed = [e.step_key or "?" for e in result.all_events if e.is_step_failure]
    checks = [
        e.asset_check_evaluation_data.check_name
        for e in result.all_events
        if e.event_type_value == "ASSET_CHECK_EVALUATION" and not e.asset_check_evaluation_data.passed
    ]
    run = SceneRun(scene, result.success, result.run_id, failed, checks)
    if result.success:
        cat = defs.resolve_job_def("catalog_job").execute_in_process(instance=instance, raise_on_error=False)
        run.success = cat.success
        run.failed_steps += [e.step_key or "?" for e in cat.all_events if e.is_step_failure]
    return run


def materialize_asset_job(instance: DagsterInstance, job: str, asset: str, config: dict[str, object]) -> SceneRun:
    """Run the unpartitioned ``job`` whose asset ``asset`` takes ``config`` (its Config fields)."""
    from pipelines.definitions import defs

    result = defs.resolve_job_def(job).execute_in_process(
        instance=instance, raise_on_error=False, run_config={"ops": {asset: {"config": config}}}
    )
    failed = [e.step_key or "?" for e in result.all_events if e.is_step_failure]
    errors = [str(e.event_specific_data.error.message) for e in result.all_events  # type: ignore[union-attr]
              if e.is_step_failure and e.event_specific_data is not None]
    return SceneRun(asset, result.success, result.run_id, failed + errors)


def materialize_dataset(instance: DagsterInstance, config: dict[str, object]) -> SceneRun:
    """Run ``dataset_job`` (the ``training_dataset`` asset) with ``config`` (its DatasetConfig fields)."""
    return materialize_asset_job(instance, "dataset_job", "training_dataset", config)
