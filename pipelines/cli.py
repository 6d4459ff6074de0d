"""The ``umi`` console command: umi_ops' commands plus those that run Dagster (``umi run``).

Dagster is imported only when such a command runs, so ``umi synth`` and ``umi sql`` start fast.
"""

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from deploy import cli as deploy_cli
from umi_ops.artifacts import data_root
from umi_ops.cli import make_app

if TYPE_CHECKING:
    from dagster import DagsterInstance

    from umi_ops.policy.train import TrainResult


def run(
    scene: Annotated[str | None, typer.Argument(help="Scene folder name under $UMI_DATA/sessions/.")] = None,
    all_scenes: Annotated[bool, typer.Option("--all", help="Every complete scene.")] = False,
    root: Annotated[Path | None, typer.Option("--data-root", help="Data root (default $UMI_DATA).")] = None,
    verbose: Annotated[bool, typer.Option("--verbose", help="Also print Dagster's own log.")] = False,
    scheduler: Annotated[str | None, typer.Option(
        help="A Dask scheduler (tcp://host:8786): run each stage as a task on its workers (README \"Scaling "
             "out\"); default: in this process.")] = None,
    wait: Annotated[bool, typer.Option("--wait", help="With --all: wait for the queued runs (starting a Dagster "
                                                     "daemon if none runs), showing overall progress.")] = False,
    in_process: Annotated[bool, typer.Option("--in-process", help="With --all: run the scenes one after another "
                                                                  "in this process instead of the queue.")] = False,
    executor: Annotated[str, typer.Option(
        help="How a scene's stages run on this machine: in-process (one after another in this process), "
             "multiprocess (each in its own process, independent ones side by side), or auto: multiprocess for "
             "footage above the working resolution (real GoPro 2.7K), in-process for small footage.")] = "auto",
) -> None:
    """Materialize every per-scene asset of SCENE through Dagster, then rebuild the catalog; prints a line per
    stage and per video. --all puts one run per complete scene in the instance's queue (run in parallel by the
    Dagster daemon, as many at once as its dagster.yaml allows)."""
    from umi_ops.scenes import is_complete, list_scenes, look

    r = data_root(root)
    if all_scenes == (scene is not None):
        typer.echo("error: give one SCENE or --all", err=True)
        raise typer.Exit(2)
    if all_scenes:
        scenes = []
        for s in list_scenes(r):
            ok, why = is_complete(look(r, s), None, 0.0, settle_s=float("inf"))
            (scenes.append(s) if ok else typer.echo(f"skip {s}: {why}", err=True))
    else:
        assert scene is not None
        if not (r / "sessions" / scene / "raw_videos").is_dir():
            typer.echo(f"error: {r / 'sessions' / scene / 'raw_videos'} does not exist", err=True)
            raise typer.Exit(2)
        scenes = [scene]
    from pipelines.run import EXECUTORS, instance_for, resolve_executor, start_fork_server

    if scenes and scheduler is None and not all_scenes and executor in EXECUTORS and \
            resolve_executor(executor, r / "sessions" / scenes[0]) == "multiprocess":
        start_fork_server()  # while the instance opens and the run is created
    instance = instance_for(r)
    if all_scenes and not in_process and scheduler is None:
        raise typer.Exit(_run_queued(instance, scenes, r, wait))
    failed = 0
    for s in scenes:
        failed += not _run_here(instance, s, r, verbose, scheduler, executor)
    raise typer.Exit(1 if failed else 0)


def _scene_summary(r: Path, scene: str, ok: bool, run_id: str, why: str = "") -> None:
    from umi_ops.catalog import format_table, query

    typer.echo(f"{scene}: {'ok' if ok else f'FAILED ({why})'} (run {run_id})")
    if ok:
        cols, rows = query(r, "SELECT role, status, count(*) AS videos, round(sum(duration_s), 1) AS seconds "
                              f"FROM videos WHERE scene = '{scene}' GROUP BY ALL ORDER BY ALL")
        typer.echo(format_table(cols, rows))


def _run_here(instance: "DagsterInstance", scene: str, r: Path, verbose: bool, scheduler: str | None,
              executor: str = "auto") -> bool:
    from pipelines.run import EXECUTORS, materialize_scene

    if executor not in EXECUTORS:
        typer.echo(f"error: --executor must be one of {', '.join(EXECUTORS)}, not {executor!r}", err=True)
        raise typer.Exit(2)

    typer.echo(f"materializing {scene} ...", err=True)
    res = materialize_scene(scene, instance, say=lambda line: typer.echo(line, err=True), verbose=verbose, root=r,
                            scheduler=scheduler, executor=executor)
    checks = f"; failed checks: {', '.join(res.failed_checks)}" if res.failed_checks else ""
    _scene_summary(r, scene, res.success, res.run_id + checks if res.success else res.run_id,
                   ", ".join(res.failed_steps) + checks)
    return res.success


def _run_queued(instance: "DagsterInstance", scenes: list[str], r: Path, wait: bool) -> int:
    """--all through the queue: submit one run per scene; with ``wait``, follow them (a daemon started for it if
    none runs), rebuild the catalog once here (its one writer), and print each scene's summary."""
    from pipelines.queue import (
        daemon,
        daemon_running,
        run_slots,
        submit_scenes,
        wait_for_runs,
        workers_per_run,
    )
    from pipelines.run import rebuild_catalog

    if not scenes:
        typer.echo("no complete scene to run")
        return 0
    runs = submit_scenes(instance, scenes, r)
    typer.echo(f"queued {len(runs)} scene runs ({run_slots(instance)} at once, {workers_per_run(instance)} worker(s) "
               f"per stage): " + ", ".join(f"{s} {rid}" for s, rid in runs.items()), err=True)
    if not wait:
        if not daemon_running(instance):
            typer.echo("no Dagster daemon is running for this instance: the runs wait in the queue until one does "
                       "(`umi ui`, or `dagster-daemon run -m pipelines.definitions`), or re-run with --wait", err=True)
        return 0
    with daemon(instance, r / "logs" / "dagster_daemon.log") as started:
        if started:
            typer.echo(f"started a Dagster daemon for the queue (log {r / 'logs' / 'dagster_daemon.log'})", err=True)
        outcomes = wait_for_runs(instance, runs, say=lambda line: typer.echo(line, err=True))
    ok = [o for o in outcomes if o.status == "SUCCESS"]
    if ok:
        cat = rebuild_catalog(instance, r)
        if not cat.success:
            typer.echo(f"catalog FAILED: {'; '.join(cat.failed_steps)}", err=True)
            return 1
    for o in outcomes:
        _scene_summary(r, o.scene, o.status == "SUCCESS", o.run_id, o.status.lower())
    return 0 if len(ok) == len(outcomes) else 1


def dataset(
    name: Annotated[str, typer.Option(help="Dataset folder under $UMI_DATA/artifacts/training_dataset/.")] = "default",
    scene: Annotated[list[str] | None, typer.Option("--scene", help="A scene to include (repeat; default all).")] = None,
    where: Annotated[str, typer.Option(help="SQL condition on the episodes view, e.g. 'feasible_ur5e'.")] = "",
    image_size: Annotated[int | None, typer.Option(help="Square image size for the policy (default: the "
                                                       "training_dataset asset's).")] = None,
    mirror_swap: Annotated[bool | None, typer.Option("--mirror-swap/--no-mirror-swap",
                                                     help="UMI's digital mirror reflection (default: the "
                                                          "asset's).")] = None,
    root: Annotated[Path | None, typer.Option("--data-root", help="Data root (default $UMI_DATA).")] = None,
) -> None:
    """Build the training dataset (UMI zarr replay buffer + LeRobot v3) from the catalog's valid episodes."""
    import json

    r = data_root(root)
    if not (r / "catalog.duckdb").exists():
        typer.echo(f"error: {r / 'catalog.duckdb'} does not exist; run `umi run SCENE` first", err=True)
        raise typer.Exit(2)
    from pipelines.run import instance_for, materialize_dataset

    cfg = _given(name=name, scenes=list(scene or []), where=where, image_size=image_size, mirror_swap=mirror_swap)
    res = materialize_dataset(instance_for(r), cfg, root=r, say=lambda line: typer.echo(line, err=True))
    if not res.success:
        typer.echo(f"dataset FAILED: {'; '.join(res.failed_steps)} (run {res.run_id})", err=True)
        raise typer.Exit(1)
    out = r / "artifacts" / "training_dataset" / name
    info = json.loads((out / "dataset_info.json").read_text()) if (out / "dataset_info.json").exists() else {}
    typer.echo(f"dataset {name}: {info.get('n_episodes', '?')} episodes, {info.get('n_frames', '?')} frames "
               f"-> {out} (run {res.run_id})")


def evaluate(
    checkpoint: Annotated[str, typer.Option(help="Checkpoint folder under $UMI_DATA/checkpoints/, or 'scripted'.")]
    = "default",
    task: Annotated[str | None, typer.Option(help="cup_arrangement, dynamic_toss or box_lift (two arms; default: "
                                                  "the asset's).")] = None,
    robot: Annotated[list[str] | None, typer.Option("--robot", help="A simulated arm (repeat; default ur5e and "
                                                    "franka).")] = None,
    episodes: Annotated[int | None, typer.Option(min=1, help="Seeded episodes per robot (default: the "
                                                 "policy_evaluation asset's).")] = None,
    no_latency_matching: Annotated[bool, typer.Option("--no-latency-matching", help="The ablation.")] = False,
    seed: Annotated[int | None, typer.Option(help="Seed of the episodes' initial states (default: the asset's).")]
    = None,
    root: Annotated[Path | None, typer.Option("--data-root", help="Data root (default $UMI_DATA).")] = None,
) -> None:
    """Materialize policy_evaluation through Dagster: the checkpoint on every robot, then the success table."""

    r = data_root(root)
    from pipelines.run import instance_for, materialize_asset_job

    cfg = _given(checkpoint=checkpoint, task=task, robots=list(robot) if robot else None, episodes=episodes,
                 latency_matching=False if no_latency_matching else None, seed=seed)
    res = materialize_asset_job(instance_for(r), "evaluation_job", "policy_evaluation", cfg, root=r,
                               say=lambda line: typer.echo(line, err=True))
    if not res.success:
        typer.echo(f"evaluation FAILED: {'; '.join(res.failed_steps)} (run {res.run_id})", err=True)
        raise typer.Exit(1)
    import pyarrow.parquet as pq

    from deploy.evaluation import success_table

    out = r / "artifacts" / "policy_evaluation" / checkpoint
    typer.echo(success_table(pq.read_table(out / "results.parquet").to_pylist()))
    typer.echo(f"results, videos and joint-velocity plots in {out} (run {res.run_id})")


def ui(
    port: Annotated[int, typer.Option(help="Port of the web UI.")] = 3000,
    root: Annotated[Path | None, typer.Option("--data-root", help="Data root (default $UMI_DATA).")] = None,
) -> None:
    """Start the Dagster UI and daemon (``dagster dev``) on the data root: sensors tick, runs go to its instance.
    Prints the lineage link with every group expanded (the UI opens them collapsed)."""
    import os
    import shutil
    import sys

    r = data_root(root).resolve()
    env = {**os.environ, "UMI_DATA": str(r), "DAGSTER_HOME": os.environ.get("DAGSTER_HOME") or str(r / "dagster_home")}
    from pipelines.run import instance_for

    os.environ["DAGSTER_HOME"] = env["DAGSTER_HOME"]  # the process is replaced by dagster dev right below
    instance_for(r).dispose()  # a new home gets its dagster.yaml (PostgreSQL when $UMI_DAGSTER_PG is set)
    typer.echo(f"UMI_DATA={r} DAGSTER_HOME={env['DAGSTER_HOME']}")
    typer.echo(f"lineage, every group open: http://127.0.0.1:{port}{lineage_link()}")
    dagster = shutil.which("dagster", path=str(Path(sys.executable).parent)) or "dagster"
    os.execvpe(dagster, [dagster, "dev", "-m", "pipelines.definitions", "-p", str(port)], env)


def lineage_link() -> str:
    """The UI's global lineage path with every asset group expanded (Dagster opens it with all collapsed)."""
    from pipelines.definitions import defs

    graph = defs.resolve_asset_graph()
    groups = sorted({graph.get(k).group_name for k in graph.get_all_asset_keys()} - {None})
    return "/asset-groups?expanded=" + ",".join(f"global@global:{g}" for g in groups)  # the UI's group ids


def _given(**options: object) -> dict[str, object]:
    """The options given on the command line (None: not given, the asset config's default applies)."""
    return {k: v for k, v in options.items() if v is not None}


def _record_checkpoint(res: "TrainResult", picture: Path) -> None:
    from pipelines.assets.training import record_trained_checkpoint

    if record_trained_checkpoint(res, picture, data_root()):
        typer.echo(f"recorded in Dagster as a materialization of trained_checkpoint ({res.out_dir.name})")


def register(app: typer.Typer) -> None:
    """Add the Dagster-backed commands to ``app``, and record what ``umi train`` trains into the data root as a
    ``trained_checkpoint`` materialization."""
    from umi_ops.policy.cli import AFTER_TRAIN

    if _record_checkpoint not in AFTER_TRAIN:
        AFTER_TRAIN.append(_record_checkpoint)
    app.command("run")(run)
    app.command("dataset")(dataset)
    app.command("evaluate")(evaluate)
    app.command("ui")(ui)


#: The installed ``umi``: every command, assembled here and only here.
app = make_app(deploy_cli.register, register)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
