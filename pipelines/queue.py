"""Many scenes at once on one machine: one ``scene_job`` run per scene through the instance's run queue.

A new ``$DAGSTER_HOME`` gets a ``dagster.yaml`` (:func:`pipelines.run.instance_yaml`) whose queue runs at most
``max_concurrent_runs`` runs at once (the machine's cores, capped at :data:`MAX_QUEUED_RUNS`), one run per scene
at a time (the ``umi/scene`` tag) and one training at a time (``umi/heavy``). :func:`submit_scenes` puts the runs
in the queue with the stages' worker pools sized so the concurrent runs share the cores instead of
oversubscribing them; the Dagster daemon (``umi ui``, ``dagster-daemon run``, or the one :func:`daemon` starts)
launches each in its own process. :func:`wait_for_runs` follows them to the end.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dagster import DagsterInstance, DagsterRunStatus

from pipelines.run import QUIET, Say, data_config, with_stage_workers

SCENE_TAG = "umi/scene"
HEAVY_TAG = "umi/heavy"
#: the most runs the written dagster.yaml lets the queue run at once, whatever the cores
MAX_QUEUED_RUNS = 8
CODE = "pipelines.definitions"
DONE = {DagsterRunStatus.SUCCESS, DagsterRunStatus.FAILURE, DagsterRunStatus.CANCELED}


def queued_runs_limit() -> int:
    """Runs the queue runs at once in a new ``dagster.yaml``: one per core (each with one worker per stage)."""
    return max(1, min(os.cpu_count() or 1, MAX_QUEUED_RUNS))


def queue_yaml(max_runs: int) -> str:
    """The ``concurrency`` section of the ``dagster.yaml`` :func:`pipelines.run.instance_for` writes."""
    return (
        "concurrency:\n"
        "  runs:\n"
        f"    max_concurrent_runs: {max_runs}\n"
        "    tag_concurrency_limits:\n"
        f"      - key: {SCENE_TAG}\n"
        "        value:\n"
        "          applyLimitPerUniqueValue: true\n"
        "        limit: 1\n"
        f"      - key: {HEAVY_TAG}\n"
        "        limit: 1\n"
    )


def run_slots(instance: DagsterInstance) -> int:
    """How many runs the instance's queue runs at once (1 when it has no limit set)."""
    queue = instance.get_concurrency_config().run_queue_config  # None: the instance has no run queue
    limit = queue.max_concurrent_runs if queue is not None else None
    return int(limit) if limit is not None and int(limit) > 0 else 1


def workers_per_run(instance: DagsterInstance) -> int:
    """A stage's worker processes in a queued run: the cores shared among the runs that run at once."""
    return max(1, (os.cpu_count() or 1) // run_slots(instance))


def queued_run_config(instance: DagsterInstance, root: Path | None) -> dict[str, Any]:
    """Run config of a queued scene run: the data root (None: ``$UMI_DATA`` where it runs), the stages' share
    of the cores (:func:`workers_per_run`), the in-process executor."""
    cfg = with_stage_workers(data_config(root), workers_per_run(instance))
    # the run's steps one after another in the run's own process: a process per step would import the stack
    # (PyAV, pycolmap, gtsam, MuJoCo) again for each; a scene's stages form a chain anyway
    cfg["execution"] = {"config": {"in_process": {}}}
    return cfg


def submit_scenes(instance: DagsterInstance, scenes: list[str], root: Path | None) -> dict[str, str]:
    """Queue one ``scene_job`` run per scene (registered as partitions first); scene -> run id."""
    from dagster._cli.job import (
        _create_run,  # Dagster's own `dagster job launch`, without a workspace per run
    )
    from dagster._cli.workspace.cli_target import (
        get_code_location_from_workspace,
        get_remote_job_from_remote_repo,
        get_remote_repository_from_code_location,
        get_workspace_from_cli_opts,
    )
    from dagster.version import __version__
    from dagster_shared.cli import WorkspaceOpts

    from pipelines.partitions import scenes_partitions

    name = scenes_partitions.name or "scenes"
    known = set(instance.get_dynamic_partitions(name))
    instance.add_dynamic_partitions(name, [s for s in scenes if s not in known])
    run_config = {**QUIET, **queued_run_config(instance, root)}
    ids: dict[str, str] = {}
    with get_workspace_from_cli_opts(instance, __version__, WorkspaceOpts(module_name=(CODE,))) as workspace:
        location = get_code_location_from_workspace(workspace, None)
        repo = get_remote_repository_from_code_location(location, None)
        job = get_remote_job_from_remote_repo(repo, "scene_job")
        for scene in scenes:
            run = _create_run(instance=instance, code_location=location, remote_repo=repo, remote_job=job,
                              run_config=run_config, tags={"dagster/partition": scene, SCENE_TAG: scene},
                              op_selection=None, run_id=None)
            ids[scene] = instance.submit_run(run.run_id, workspace).run_id
    return ids


def daemon_running(instance: DagsterInstance, within_s: float = 60.0) -> bool:
    """Whether a Dagster daemon has reported a heartbeat to this instance within ``within_s``."""
    beats = instance.get_daemon_heartbeats()
    now = time.time()
    return any(now - b.timestamp < within_s for b in beats.values())


@contextmanager
def daemon(instance: DagsterInstance, log: Path) -> Iterator[bool]:
    """A ``dagster-daemon`` for the body unless one is already running (yields whether it started one); stopped by
    its pid at the end. Its output goes to ``log``."""
    if daemon_running(instance):
        yield False
        return
    exe = Path(sys.executable).parent / "dagster-daemon"
    env = {**os.environ, "DAGSTER_HOME": str(instance.root_directory)}
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("ab") as out:
        proc = subprocess.Popen([str(exe), "run", "-m", CODE], env=env, stdout=out, stderr=subprocess.STDOUT)
    try:
        yield True
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@dataclass
class RunOutcome:
    scene: str
    run_id: str
    status: str
    wall_s: float


def wait_for_runs(instance: DagsterInstance, runs: dict[str, str], say: Say | None = None,
                  every_s: float = 1.0, timeout_s: float | None = None) -> list[RunOutcome]:
    """Poll until every run of ``runs`` (scene -> run id) has ended; ``say`` gets a line whenever a run starts or
    ends, with the overall count. A TimeoutError after ``timeout_s``."""
    t0 = time.monotonic()
    seen: dict[str, DagsterRunStatus] = {}
    started: dict[str, float] = {}
    out: dict[str, RunOutcome] = {}
    while len(out) < len(runs):
        for scene, rid in runs.items():
            run = instance.get_run_by_id(rid)
            status = run.status if run is not None else DagsterRunStatus.NOT_STARTED
            if seen.get(scene) == status:
                continue
            seen[scene] = status
            if status == DagsterRunStatus.STARTED:
                started[scene] = time.monotonic()
            if status in DONE:
                out[scene] = RunOutcome(scene, rid, status.value, time.monotonic() - started.get(scene, t0))
            if say is not None:
                say(f"{scene} | {status.value.lower()} ({len(out)}/{len(runs)} scenes done, "
                    f"{sum(s == DagsterRunStatus.STARTED for s in seen.values())} running)")
        if len(out) < len(runs):
            if timeout_s is not None and time.monotonic() - t0 > timeout_s:
                raise TimeoutError(f"runs still going after {timeout_s} s: "
                                   f"{sorted(set(runs) - set(out))}")
            time.sleep(every_s)
    return [out[s] for s in runs]
