"""Plain typer command functions of ``deploy``; ``umi`` registers them (``umi calibrate-latency``)."""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

if TYPE_CHECKING:
    from deploy.latency import LatencyCalibration


ROBOT_HELP = ("Robot: ur5e or franka (the simulated arm), or franky:HOST[:PORT], a Franka FR3 driven through "
              "franky-control (HOST 127.x: the franky-sim simulator, python -m deploy.franky_server).")
START_SIM_HELP = ("With --robot franky:127.x.y.z: start the local franky-sim server (python -m deploy.franky_server) "
                  "for this command when none answers there, and stop it after.")



def _check_franky_address(robot: str) -> None:
    """Exit 2 with the reason when ``robot`` is not a usable ``franky:HOST[:PORT]``."""
    from deploy.franky_backend import parse_address

    try:
        parse_address(robot)
    except ValueError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None


def calibrate_latency_command(
    robot: Annotated[str, typer.Option("--robot", help=ROBOT_HELP)] = "ur5e",
    out: Annotated[Path | None, typer.Option("--out", help="Latency file to write "
                                             "(default $UMI_DATA/calibration/latency_<robot>.json).")] = None,
    duration: Annotated[float, typer.Option("--duration", help="Seconds of sinusoid motion.")] = 6.0,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the simulated camera jitter.")] = 0,
    root: Annotated[Path | None, typer.Option("--data-root", help="Data root (default $UMI_DATA).")] = None,
    start_sim: Annotated[bool, typer.Option("--start-sim", help=START_SIM_HELP)] = False,
) -> None:
    """Measure ROBOT's arm, gripper, camera and proprioception latencies and write the latency file."""
    from deploy.latency import CalibrationConfig, calibrate_latency, default_latency_path
    from deploy.sim_arm import SimArm, SimArmConfig, SimLatencies
    from umi_ops.kinematics.robots import ROBOT_NAMES

    if robot.startswith("franky:"):
        from deploy.franky_backend import calibrate_franky
        from deploy.franky_server import franky_session

        _check_franky_address(robot)
        with franky_session(robot, start_sim) as address:
            cal = calibrate_franky(address, duration_s=duration)
        _report(cal, out or default_latency_path("franky", root))
        return
    if robot not in ROBOT_NAMES:
        typer.echo(f"error: unknown robot {robot!r}; known: {', '.join(ROBOT_NAMES)}", err=True)
        raise typer.Exit(2)
    arm = SimArm(SimArmConfig(robot=robot), SimLatencies(seed=seed))
    arm.connect()
    try:
        cal = calibrate_latency(arm, config=CalibrationConfig(duration_s=duration))
    finally:
        arm.close()
    _report(cal, out or default_latency_path(robot, root))


def _report(cal: LatencyCalibration, out: Path) -> None:
    path = cal.write(out)
    for key in ("arm_s", "gripper_s", "camera_s", "proprio_s"):
        typer.echo(f"{key:10s} {getattr(cal, key) * 1000:7.1f} ms  ({cal.method[key]})")
    typer.echo(f"wrote {path}")


def deploy_command(
    policy: Annotated[str, typer.Option("--policy", help="'scripted' or a checkpoint directory (umi train).")] = "scripted",
    robot: Annotated[str, typer.Option("--robot", help=ROBOT_HELP)] = "ur5e",
    task: Annotated[str, typer.Option("--task", help="cup_arrangement, dynamic_toss or box_lift (two arms).")]
    = "cup_arrangement",
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="Seeded episodes to run.")] = 20,
    no_latency_matching: Annotated[bool, typer.Option("--no-latency-matching",
                                                      help="Ablation: take every latency as zero.")] = False,
    speed: Annotated[float | None, typer.Option("--speed", help="Execution speed factor (default: the task's; "
                                                "cup_arrangement 0.5).")] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Write results.parquet, rollout videos and the "
                                             "joint-velocity plot here.")] = None,
    latency: Annotated[Path | None, typer.Option("--latency", help="Latency file (default "
                                                 "$UMI_DATA/calibration/latency_<robot>.json).")] = None,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the episodes' initial states.")] = 0,
    videos: Annotated[int, typer.Option("--videos", min=0, help="Episodes to film (with --out).")] = 1,
    steps_per_inference: Annotated[int | None, typer.Option(
        "--steps-per-inference", min=1, help="Policy steps executed between inferences, at most the policy's action "
        "horizon (default: the policy's: scripted 6 of 16, a checkpoint its n_action_steps).")] = None,
    inference_s: Annotated[float, typer.Option("--inference-s", min=0.0, help="Simulated inference time (s) "
                                               "between observing and sending.")] = 0.0,
    base_move: Annotated[str | None, typer.Option("--base-move", help="T,DX,DY: at T s into each episode move "
                                                  "the robot base by (DX, DY) m without telling it.")] = None,
    root: Annotated[Path | None, typer.Option("--data-root", help="Data root (default $UMI_DATA).")] = None,
    start_sim: Annotated[bool, typer.Option("--start-sim", help=START_SIM_HELP)] = False,
) -> None:
    """Run EPISODES seeded episodes of TASK on ROBOT (simulated, or a franky FR3) through the latency-matched
    controller and print the success table."""
    from tqdm import tqdm

    from deploy.evaluation import evaluate_policy, success_table
    from deploy.tasks import DEPLOY_TASKS
    from umi_ops.kinematics.robots import ROBOT_NAMES

    backend = "sim"
    if robot.startswith("franky:"):
        _check_franky_address(robot)
        backend, robot = robot, "franka"
    if robot not in ROBOT_NAMES:
        typer.echo(f"error: unknown robot {robot!r}; known: {', '.join(ROBOT_NAMES)}", err=True)
        raise typer.Exit(2)
    if task not in DEPLOY_TASKS:
        typer.echo(f"error: unknown task {task!r}; known: {', '.join(sorted(DEPLOY_TASKS))}", err=True)
        raise typer.Exit(2)
    move = None
    if base_move:
        try:
            tm, dx, dy = (float(v) for v in base_move.split(","))
        except ValueError:
            typer.echo(f"error: --base-move wants T,DX,DY (three numbers), got {base_move!r}", err=True)
            raise typer.Exit(2) from None
        move = (tm, dx, dy)
    bar = tqdm(total=episodes, desc=f"{task} on {robot if backend == 'sim' else backend}", unit="episode")
    ok = 0

    def progress(_robot: str, e: int, row: dict[str, object]) -> None:
        nonlocal ok
        ok += bool(row["success"])
        bar.update(1)
        bar.set_postfix(success=f"{ok}/{e + 1}")
        if not row["success"]:
            tqdm.write(f"episode {e}: failed: {row['detail']}" + (f" (stopped: {row['stop_reason']})"
                                                                  if row["stop_reason"] else ""))

    try:
        with contextlib.ExitStack() as stack:
            if backend != "sim":
                from deploy.franky_server import franky_session

                backend = stack.enter_context(franky_session(backend, start_sim, task))
            results = evaluate_policy(policy, [robot], task, episodes, out, root=root,
                                      latency_matching=not no_latency_matching, speed=speed, seed=seed, videos=videos,
                                      progress=progress, steps_per_inference=steps_per_inference,
                                      inference_s=inference_s, base_move=move, backend=backend, latency_file=latency,
                                      log_fn=tqdm.write)
    except (ValueError, FileNotFoundError) as e:
        bar.close()
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    bar.close()
    typer.echo(success_table([r.row for r in results]))
    if out is not None:
        typer.echo(f"wrote {Path(out) / 'results.parquet'}, {Path(out) / f'joint_velocity_{robot}.png'}"
                   + (f" and {min(videos, episodes)} video(s) under {Path(out) / 'videos'}" if videos else ""))


def replay_command(
    scene: Annotated[str, typer.Option("--scene", help="A virtual session under $UMI_DATA/sessions/ (umi synth), "
                                       "processed by `umi run SCENE`.")],
    robot: Annotated[str, typer.Option("--robot", help="ur5e or franka (the simulated arm).")] = "ur5e",
    out: Annotated[Path | None, typer.Option("--out", help="Write results.parquet here.")] = None,
    speed: Annotated[float | None, typer.Option("--speed", help="Execution speed factor (default: the task's; "
                                                "cup_arrangement 0.5).")] = None,
    episode: Annotated[list[str] | None, typer.Option("--episode", help="An episode id to replay (repeat; default "
                                                      "every valid episode ROBOT can follow).")] = None,
    root: Annotated[Path | None, typer.Option("--data-root", help="Data root (default $UMI_DATA).")] = None,
) -> None:
    """Replay SCENE's own demonstration episodes open loop on ROBOT (SLAM trajectory and gripper widths through
    the latency-matched controller, the objects where the demo found them) and say which do the task."""
    from tqdm import tqdm

    from deploy.replay import ReplayError, ReplayReport, format_report, replay_scene, replay_table
    from umi_ops.artifacts import write_table_atomic

    if speed is not None and not speed > 0:
        typer.echo(f"error: --speed must be > 0, got {speed}", err=True)
        raise typer.Exit(2)
    bar: tqdm[None] | None = None
    ok = 0

    def plan(report: ReplayReport, n: int) -> None:
        nonlocal bar
        note = f" ({report.n_infeasible} infeasible for {robot} not run)" if report.n_infeasible else ""
        typer.echo(f"{scene}: replaying {n} episode(s) of {report.task} on {robot}{note}", err=True)
        bar = tqdm(total=n, desc=f"replay {scene} on {robot}", unit="episode")

    def progress(done: int, total: int, row: dict[str, object]) -> None:
        nonlocal ok
        ok += bool(row["success"])
        if bar is not None:
            bar.update(1)
            bar.set_postfix(success=f"{ok}/{done}")

    try:
        report = replay_scene(scene, robot, root, speed=speed, episode_ids=episode, progress=progress, on_plan=plan,
                              log_fn=lambda m: typer.echo(m, err=True))
    except (ReplayError, FileNotFoundError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    finally:
        if bar is not None:
            bar.close()
    typer.echo(format_report(report))
    if out is not None:
        path = write_table_atomic(replay_table(report.rows), Path(out) / "results.parquet")
        typer.echo(f"wrote {path}")


def register(app: typer.Typer) -> None:
    """Add the deployment commands to ``app`` (``pipelines.cli`` assembles the ``umi`` app)."""
    app.command("calibrate-latency")(calibrate_latency_command)
    app.command("deploy")(deploy_command)
    app.command("replay")(replay_command)
