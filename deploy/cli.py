"""Plain typer command functions of ``deploy``; ``umi`` registers them (``umi calibrate-latency``)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def calibrate_latency_command(
    robot: Annotated[str, typer.Option("--robot", help="Robot model: ur5e or franka (the simulated arm).")] = "ur5e",
    out: Annotated[Path | None, typer.Option("--out", help="Latency file to write "
                                             "(default $UMI_DATA/calibration/latency_<robot>.json).")] = None,
    duration: Annotated[float, typer.Option("--duration", help="Seconds of sinusoid motion.")] = 6.0,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the simulated camera jitter.")] = 0,
    root: Annotated[Path | None, typer.Option("--data-root", help="Data root (default $UMI_DATA).")] = None,
) -> None:
    """Measure the simulated ROBOT's arm, gripper, camera and proprioception latencies and write the latency file."""
    from deploy.latency import CalibrationConfig, calibrate_latency, default_latency_path
    from deploy.sim_arm import SimArm, SimArmConfig, SimLatencies
    from umi_ops.kinematics.robots import ROBOT_NAMES

    if robot not in ROBOT_NAMES:
        typer.echo(f"error: unknown robot {robot!r}; known: {', '.join(ROBOT_NAMES)}", err=True)
        raise typer.Exit(2)
    arm = SimArm(SimArmConfig(robot=robot), SimLatencies(seed=seed))
    arm.connect()
    try:
        cal = calibrate_latency(arm, config=CalibrationConfig(duration_s=duration))
    finally:
        arm.close()
    path = cal.write(out or default_latency_path(robot, root))
    for key in ("arm_s", "gripper_s", "camera_s", "proprio_s"):
        typer.echo(f"{key:10s} {getattr(cal, key) * 1000:7.1f} ms  ({cal.method[key]})")
    typer.echo(f"wrote {path}")
