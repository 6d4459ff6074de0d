"""Materialize scenes through Dagster from Python or the CLI: the same jobs the UI and the sensor run."""

import os
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dagster import DagsterInstance
from dagster._core.utils import make_new_run_id

from pipelines.partitions import scenes_partitions
from umi_ops.artifacts import data_root


@dataclass
class SceneRun:
    scene: str
    success: bool
    run_id: str
    failed_steps: list[str] = field(default_factory=list)
    failed_checks: list[str] = field(default_factory=list)


#: the environment variable naming the PostgreSQL database of the Dagster instance (SQLite when unset)
PG_ENV = "UMI_DAGSTER_PG"
PG_SCHEME = "postgresql+psycopg2://"


def instance_yaml(postgres: bool) -> str:
    """The ``dagster.yaml`` :func:`instance_for` writes into a new ``$DAGSTER_HOME``: telemetry off; run, event and
    schedule storage in PostgreSQL at the URL in ``$UMI_DAGSTER_PG`` when ``postgres`` (read when the instance
    loads, so the password stays out of the file), else Dagster's SQLite files in the folder; the run queue's
    limits (:func:`pipelines.queue.queue_yaml`)."""
    text = "telemetry:\n  enabled: false\n"
    if postgres:
        text += f"storage:\n  postgres:\n    postgres_url:\n      env: {PG_ENV}\n"
    from pipelines.queue import queue_yaml, queued_runs_limit

    return text + queue_yaml(queued_runs_limit())


def instance_for(root: Path) -> DagsterInstance:
    """The persistent instance at ``$DAGSTER_HOME`` (default ``<root>/dagster_home``). A new home gets
    :func:`instance_yaml`: PostgreSQL storage when ``$UMI_DAGSTER_PG`` is set, SQLite otherwise."""
    from umi_ops.artifacts import write_text_atomic

    home = Path(os.environ.get("DAGSTER_HOME") or Path(root).resolve() / "dagster_home")
    home.mkdir(parents=True, exist_ok=True)
    cfg = home / "dagster.yaml"
    url = os.environ.get(PG_ENV, "")
    postgres = bool(url)
    if postgres and not url.startswith(PG_SCHEME):
        raise ValueError(f"${PG_ENV} must be a {PG_SCHEME}USER:PASSWORD@HOST:PORT/DATABASE URL (Dagster's PostgreSQL "
                         f"storage needs the psycopg2 driver), got {url.split('://')[0]}://...")
    if not cfg.exists():
        write_text_atomic(cfg, instance_yaml(postgres))
    elif postgres and "postgres" not in cfg.read_text():
        raise ValueError(f"{cfg}: ${PG_ENV} is set but this instance keeps its runs in SQLite; point DAGSTER_HOME at "
                         f"a new folder (umi writes a PostgreSQL dagster.yaml there) or add a postgres storage to it")
    return DagsterInstance.from_config(str(home))


def data_config(root: Path | str | None) -> dict[str, Any]:
    """Run config that points the run's resources (the data root, the Parquet IO manager) at ``root``; empty for
    None (the resources then read ``$UMI_DATA``). How the CLI hands its ``--data-root`` to Dagster: a resource's
    config, never the process environment."""
    if root is None:
        return {}
    r = str(Path(root).resolve())
    return {"resources": {"umi": {"config": {"root": r}}, "parquet_io": {"config": {"root": r}}}}


def with_stage_workers(run_config: dict[str, Any], workers: int) -> dict[str, Any]:
    """``run_config`` with the ``umi`` resource's ``workers`` (the processes a stage may use) set to ``workers``."""
    resources = run_config.get("resources", {})
    umi = resources.get("umi", {}).get("config", {})
    return {**run_config, "resources": {**resources, "umi": {"config": {**umi, "workers": workers}}}}


Say = Callable[[str], None]
#: run config that keeps Dagster's own console log quiet (its events still go to the instance's event log)
QUIET: dict[str, Any] = {"loggers": {"console": {"config": {"log_level": "CRITICAL"}}}}


def progress_line(label: str, entry: Any, started: dict[str, float]) -> str | None:
    """One line for a run's event log entry: a step starting, finishing (with its time) or failing, or an asset's
    own info/warning message (its per-video progress); None for the rest of Dagster's events."""
    step = entry.step_key or "run"
    ev = entry.dagster_event
    if ev is None:
        if entry.level < 20 or not entry.user_message:  # below logging.INFO
            return None
        msg = str(entry.user_message)
        msg = msg[len(label) + 2:] if msg.startswith(f"{label}: ") else msg
        return f"{label} | {step}: {msg}"
    kind = ev.event_type_value
    if kind == "STEP_START":
        started[step] = entry.timestamp
        return f"{label} | {step}: started"
    if kind == "STEP_SUCCESS":
        return f"{label} | {step}: done in {entry.timestamp - started.get(step, entry.timestamp):.0f} s"
    if kind == "STEP_FAILURE":
        err = getattr(ev.event_specific_data, "error", None)
        why = str(err.message).strip().splitlines()[0] if err is not None and err.message else "failed"
        return f"{label} | {step}: FAILED: {why}"
    return None


@contextmanager
def watching(instance: DagsterInstance, run_id: str, label: str, say: Say | None,
             every_s: float = 0.5) -> Iterator[None]:
    """While the body runs ``run_id``, print its progress lines (:func:`progress_line`) as they land in the
    instance's event log (from a thread; the run itself stays on the calling thread)."""
    if say is None:
        yield
        return
    stop = threading.Event()
    cursor: str | None = None
    started: dict[str, float] = {}

    resolved: list[str] = []

    def current_id() -> str | None:
        """``run_id``, or the run tagged ``umi/request=run_id`` (a run execute_job started under its own id)."""
        if not resolved:
            if instance.has_run(run_id):
                resolved.append(run_id)
            else:
                from dagster import RunsFilter

                runs = instance.get_runs(RunsFilter(tags={REQUEST_TAG: run_id}), limit=1)
                if runs:
                    resolved.append(runs[0].run_id)
        return resolved[0] if resolved else None

    def drain() -> None:
        nonlocal cursor
        rid = current_id()
        if rid is None:
            return
        while True:  # only the entries since the last look (a run's log grows to thousands of entries)
            conn = instance.get_records_for_run(rid, cursor=cursor, limit=1000)
            for rec in conn.records:
                line = progress_line(label, rec.event_log_entry, started)
                if line is not None:
                    say(line)
            cursor = conn.cursor
            if not conn.has_more:
                return

    def loop() -> None:
        while not stop.wait(every_s):
            drain()

    t = threading.Thread(target=loop, name=f"progress-{label}", daemon=True)
    t.start()
    try:
        yield
    finally:
        stop.set()
        t.join()
        drain()


#: the scene job whose steps run on a Dask cluster (``pipelines.jobs.scene_job_dask``)
DASK_JOB = "scene_job_dask"


#: the module and attribute holding the Definitions, as runs out of this process name them to Dagster
REPOSITORY = ("pipelines.definitions", "defs")
#: ``umi run --executor``: how a scene's steps run (:func:`resolve_executor`)
EXECUTORS = ("auto", "in-process", "multiprocess")
#: modules the multiprocess executor's fork server imports once, so that each step's process starts without them
PRELOAD = ["pipelines.definitions", "umi_ops.ingest.videos", "umi_ops.markers.stage", "umi_ops.slam.stage",
           "umi_ops.episodes.stage", "pipelines.forkserver"]


def start_fork_server() -> None:
    """Start the multiprocess executor's fork server now, in the background, importing :data:`PRELOAD` (about
    2 s of one core): ``umi run`` calls it before it opens the Dagster instance and creates the run, so that the
    server is up when the first step forks from it (Dagster asks for the same server and preload; a server that
    runs is reused as it is)."""
    import multiprocessing as mp
    from multiprocessing import forkserver

    mp.get_context("forkserver").set_forkserver_preload(PRELOAD)
    threading.Thread(target=forkserver.ensure_running, name="fork server", daemon=True).start()


def resolve_executor(executor: str, scene_dir: Path) -> str:
    """``in-process`` or ``multiprocess`` for ``executor`` (one of :data:`EXECUTORS`). ``auto``: ``multiprocess``
    when a recording of the scene is above the working resolution (real GoPro footage, read through proxies):
    then the stages' own work outweighs a process per step, and steps that do not need each other (the tag search
    beside the map's single-threaded global SfM) share the cores. Small footage (the default virtual camera)
    runs in this process, where a step costs no process start."""
    if executor not in EXECUTORS:
        raise ValueError(f"unknown executor {executor!r} (expected one of {', '.join(EXECUTORS)})")
    if executor != "auto":
        return executor
    import av

    from umi_ops.ingest.proxy import WORK_WIDTH

    for p in sorted((scene_dir / "raw_videos").glob("*")):
        if p.suffix.upper() != ".MP4":
            continue
        try:
            with av.open(str(p)) as c:
                if c.streams.video and int(c.streams.video[0].codec_context.width) > WORK_WIDTH:
                    return "multiprocess"
        except (av.error.FFmpegError, OSError, ValueError):
            continue  # ingest says what is wrong with it
    return "in-process"


def _run_scene_job(scene: str, instance: DagsterInstance, run_config: dict[str, Any], run_id: str,
                   scheduler: str | None, executor: str = "in-process") -> Any:
    """``scene_job`` for ``scene``: in this process; with ``executor`` ``multiprocess`` each step in a process of
    its own, as many at once as there are cores (Dagster's multiprocess executor, forked from a server that has
    the stages imported); or with ``scheduler`` (a Dask scheduler address) the same assets as ``scene_job_dask``,
    each step a task on that cluster's workers (Dagster's Dask executor)."""
    from pipelines.definitions import defs

    if scheduler is None and executor != "multiprocess":
        return defs.resolve_job_def("scene_job").execute_in_process(
            instance=instance, partition_key=scene, raise_on_error=False, run_id=run_id, run_config=run_config)
    from dagster import execute_job
    from dagster._core.definitions.reconstruct import ReconstructableRepository

    repo = ReconstructableRepository.for_module(*REPOSITORY)
    tags = {"dagster/partition": scene, REQUEST_TAG: run_id}
    if scheduler is None:
        cfg = {**run_config, "execution": {"config": {"multiprocess": {
            "max_concurrent": os.cpu_count() or 1, "start_method": {"forkserver": {"preload_modules": PRELOAD}}}}}}
        return execute_job(repo.get_reconstructable_job("scene_job"), instance, run_config=cfg, raise_on_error=False,
                           tags=tags)
    # one process per stage on a worker: a Dask worker thread stands for one core of its machine
    cfg = {**with_stage_workers(run_config, 1), "execution": {"config": {"scheduler": scheduler}}}
    return execute_job(repo.get_reconstructable_job(DASK_JOB), instance, run_config=cfg, raise_on_error=False,
                       tags=tags)


#: a tag naming the run a caller asked for (Dagster's execute_job picks its own run id)
REQUEST_TAG = "umi/request"


def materialize_scene(scene: str, instance: DagsterInstance, say: Say | None = None,
                      verbose: bool = False, root: Path | None = None, scheduler: str | None = None,
                      executor: str = "auto") -> SceneRun:
    """Register ``scene`` as a partition if needed, run ``scene_job`` for it, then ``catalog_job``. ``say``
    gets a line per stage and per video as the run goes; Dagster's own log reaches the console only with
    ``verbose`` (it is always in the run's event log, in the UI). ``root``: the data root (None: ``$UMI_DATA``).
    ``scheduler``: a Dask scheduler address (``tcp://host:8786``) to run the scene's steps on its workers (every
    worker must see the same data root and Dagster instance); None runs them on this machine, ``executor``
    (:func:`resolve_executor`) says how. The catalog is rebuilt here either way (its DuckDB file has one writer)."""

    run_config = {**data_config(root), **({} if verbose else QUIET)}

    name = scenes_partitions.name or "scenes"
    if scene not in instance.get_dynamic_partitions(name):
        instance.add_dynamic_partitions(name, [scene])
    run_id = make_new_run_id()
    t0 = time.perf_counter()
    with watching(instance, run_id, scene, say):
        how = resolve_executor(executor, data_root(root) / "sessions" / scene) if scheduler is None else "dask"
        result = _run_scene_job(scene, instance, run_config, run_id, scheduler, how)
    if say is not None:
        say(f"{scene} | scene_job {'done' if result.success else 'FAILED'} in {time.perf_counter() - t0:.0f} s")
    failed = [e.step_key or "?" for e in result.all_events if e.is_step_failure]
    if not result.success and not failed:  # the run failed outside any step (executor, cluster): say why
        failed = [f"run: {e.message}" + (f": {e.event_specific_data.error.message.strip().splitlines()[-1]}"
                                         if getattr(e.event_specific_data, "error", None) else "")
                  for e in result.all_events if e.event_type_value == "PIPELINE_FAILURE"] or ["run"]
    checks = [
        e.asset_check_evaluation_data.check_name
        for e in result.all_events
        if e.event_type_value == "ASSET_CHECK_EVALUATION" and not e.asset_check_evaluation_data.passed
    ]
    run = SceneRun(scene, result.success, result.run_id, failed, checks)
    if result.success:
        cat = rebuild_catalog(instance, root, say, verbose)
        run.success = cat.success
        run.failed_steps += cat.failed_steps
    return run


def rebuild_catalog(instance: DagsterInstance, root: Path | None = None, say: Say | None = None,
                    verbose: bool = False) -> SceneRun:
    """Run ``catalog_job`` here (the DuckDB catalog's one writer) on the data root ``root``."""
    from pipelines.definitions import defs

    cat_id = make_new_run_id()
    with watching(instance, cat_id, "catalog", say):
        cat = defs.resolve_job_def("catalog_job").execute_in_process(
            instance=instance, raise_on_error=False, run_id=cat_id,
            run_config={**data_config(root), **({} if verbose else QUIET)})
    return SceneRun("catalog", cat.success, cat_id, [e.step_key or "?" for e in cat.all_events if e.is_step_failure])


def materialize_asset_job(instance: DagsterInstance, job: str, asset: str, config: dict[str, object],
                          root: Path | None = None, say: Say | None = None, verbose: bool = False) -> SceneRun:
    """Run the unpartitioned ``job`` whose asset ``asset`` takes ``config`` (its Config fields), on the data root
    ``root`` (None: ``$UMI_DATA``). ``say`` gets a line per step and per progress message; Dagster's own log
    reaches the console only with ``verbose`` (as for :func:`materialize_scene`)."""
    from pipelines.definitions import defs

    run_id = make_new_run_id()
    run_config = {**data_config(root), **({} if verbose else QUIET), "ops": {asset: {"config": config}}}
    with watching(instance, run_id, asset, say):
        result = defs.resolve_job_def(job).execute_in_process(
            instance=instance, raise_on_error=False, run_id=run_id, run_config=run_config)
    failed = [e.step_key or "?" for e in result.all_events if e.is_step_failure]
    errors = [str(e.event_specific_data.error.message) for e in result.all_events  # type: ignore[union-attr]
              if e.is_step_failure and e.event_specific_data is not None]
    return SceneRun(asset, result.success, result.run_id, failed + errors)


def materialize_dataset(instance: DagsterInstance, config: dict[str, object], root: Path | None = None,
                        say: Say | None = None) -> SceneRun:
    """Run ``dataset_job`` (the ``training_dataset`` asset) with ``config`` (its DatasetConfig fields)."""
    return materialize_asset_job(instance, "dataset_job", "training_dataset", config, root, say)
