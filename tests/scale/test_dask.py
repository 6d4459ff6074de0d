"""Scenes on a real distributed engine: Dagster's Dask executor, a scheduler and two worker processes on
loopback; both scenes land with Parquet byte-identical to the in-process run."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.fixtures.sessions import artifact_digests
from tests.scale.conftest import SCENES, reference_run, scene_root


@pytest.mark.e2e
def test_two_scenes_on_two_dask_workers(tmp_path: Path, tiny_session, dask_scheduler: str,
                                        monkeypatch: pytest.MonkeyPatch) -> None:
    from dagster import DagsterEventType
    from distributed import Client

    from pipelines.run import instance_for, materialize_scene
    from umi_ops.catalog import query

    root = scene_root(tmp_path, tiny_session)
    reference = reference_run(root, SCENES)
    monkeypatch.setenv("DAGSTER_HOME", str(tmp_path / "dagster_home"))
    instance = instance_for(root)
    with Client(dask_scheduler) as client:
        workers = set(client.run(os.getpid).values())
    assert len(workers) == 2 and os.getpid() not in workers
    lines: list[str] = []
    for scene in SCENES:
        run = materialize_scene(scene, instance, say=lines.append, root=root, scheduler=dask_scheduler)
        assert run.success, run.failed_steps
        assert artifact_digests(root, scene) == reference[scene]
        # every step ran in a worker process of the cluster, none in this one
        pids = {r.event_log_entry.dagster_event.pid for r in instance.get_records_for_run(
            run.run_id, of_type=DagsterEventType.STEP_SUCCESS).records}
        assert instance.get_run_by_id(run.run_id).job_name == "scene_job_dask"
        assert len(pids) >= 1 and pids <= workers, (pids, workers)
    # progress reached the caller while the steps ran elsewhere
    assert any(line.startswith("second | localized_trajectories: done") for line in lines), lines
    _, rows = query(root, "SELECT scene, count(*) FROM videos GROUP BY scene ORDER BY scene")
    assert rows == [("first", 3), ("second", 3)]
