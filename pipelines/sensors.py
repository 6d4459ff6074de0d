"""Sensors: a new complete scene folder becomes a partition and a run; a scene run rebuilds the catalog.

Completeness (no run on a half-copied folder) is :mod:`umi_ops.scenes`: the marker file
``COPY_COMPLETE``, or names/sizes/mtimes unchanged for ``UMI_SENSOR_SETTLE_S`` seconds.
"""

import json
import os
import time

from dagster import (
    AssetKey,
    AssetRecordsFilter,
    AssetSelection,
    AutomationConditionSensorDefinition,
    DagsterInstance,
    DagsterRunStatus,
    DefaultSensorStatus,
    RunRequest,
    SensorEvaluationContext,
    SensorResult,
    run_status_sensor,
    sensor,
)

from pipelines.assets.ingest import FOLDER_SIGNATURE
from pipelines.jobs import catalog_job, scene_job
from pipelines.partitions import scenes_partitions
from pipelines.queue import SCENE_TAG, queued_run_config
from pipelines.resources import UmiData
from umi_ops import names
from umi_ops.scenes import DEFAULT_SETTLE_S, is_complete, list_scenes, look

#: The first and the last asset of ``scene_job``: a scene counts as processed when the last was materialized
#: after the first, whose metadata holds the folder signature it read.
FIRST_SCENE_ASSET, LAST_SCENE_ASSET = AssetKey(names.SCENE_ASSETS[0]), AssetKey(names.SCENE_ASSETS[-1])


def processed_signature(instance: DagsterInstance, scene: str) -> str | None:
    """The folder signature of the scene's last complete ``scene_job`` materialization, whoever ran it (the
    sensor, ``umi run``, the UI); None when the scene was never processed to its end."""
    def latest(key: AssetKey):  # type: ignore[no-untyped-def]
        recs = instance.fetch_materializations(AssetRecordsFilter(asset_key=key, asset_partitions=[scene]), limit=1)
        return recs.records[0] if recs.records else None

    first, last = latest(FIRST_SCENE_ASSET), latest(LAST_SCENE_ASSET)
    if first is None or last is None or last.storage_id < first.storage_id or first.asset_materialization is None:
        return None
    value = first.asset_materialization.metadata.get(FOLDER_SIGNATURE)
    return str(value.value) if value is not None and value.value else None


@sensor(job=scene_job, minimum_interval_seconds=30, default_status=DefaultSensorStatus.RUNNING)
def scene_folder_sensor(context: SensorEvaluationContext, umi: UmiData) -> SensorResult:
    """Register complete scene folders as partitions and request a run when their files change."""
    settle = float(os.environ.get("UMI_SENSOR_SETTLE_S", DEFAULT_SETTLE_S))
    cursor: dict[str, dict[str, object]] = json.loads(context.cursor) if context.cursor else {}
    known = set(context.instance.get_dynamic_partitions(scenes_partitions.name or "scenes"))
    now = time.time()
    new_parts: list[str] = []
    runs: list[RunRequest] = []
    for scene in list_scenes(umi.path):
        seen = look(umi.path, scene)
        prev = cursor.get(scene, {})
        prev_sig = prev.get("sig")
        since = now - float(prev.get("since", now))  # type: ignore[arg-type]
        ok, why = is_complete(seen, prev_sig if isinstance(prev_sig, str) else None, since, settle)
        if seen.signature != prev_sig:
            cursor[scene] = {"sig": seen.signature, "since": now, "requested": prev.get("requested")}
        if not ok:
            context.log.info(f"{scene}: waiting ({why})")
            continue
        if scene not in known:
            new_parts.append(scene)
        if cursor[scene].get("requested") == seen.signature:
            continue
        if processed_signature(context.instance, scene) == seen.signature:
            cursor[scene]["requested"] = seen.signature
            context.log.info(f"{scene}: already processed with these files (by umi run or an earlier run)")
        else:
            runs.append(RunRequest(run_key=f"{scene}:{seen.signature}", partition_key=scene, tags={SCENE_TAG: scene},
                                   run_config=queued_run_config(context.instance, None)))
            cursor[scene]["requested"] = seen.signature
            context.log.info(f"{scene}: complete ({why}), run requested")
    return SensorResult(
        run_requests=runs,
        dynamic_partitions_requests=[scenes_partitions.build_add_request(new_parts)] if new_parts else [],
        cursor=json.dumps(cursor, sort_keys=True),
    )


@run_status_sensor(
    run_status=DagsterRunStatus.SUCCESS, monitored_jobs=[scene_job], request_job=catalog_job,
    default_status=DefaultSensorStatus.RUNNING,
)
def catalog_after_scene_run(context) -> RunRequest:  # type: ignore[no-untyped-def]
    """After each successful scene run, rebuild the DuckDB catalog (runs one at a time)."""
    return RunRequest(run_key=f"catalog-after-{context.dagster_run.run_id}")


# The training dataset declares AutomationCondition.eager(): when a scene run updates the catalog, this
# sensor (on by default, unlike Dagster's implicit one) re-materializes the dataset from the catalog.
dataset_automation = AutomationConditionSensorDefinition(
    "dataset_automation", target=AssetSelection.groups("dataset"), default_status=DefaultSensorStatus.RUNNING,
    minimum_interval_seconds=60,
)
