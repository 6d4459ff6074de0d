"""Closed-loop success of the scripted policy on the simulated arms, and the latency-matching ablation.

Runs N seeded episodes per (task, robot, latency matching) through the latency-matched controller, prints
the success table, and writes ``benchmarks/out/deploy_success.parquet`` plus the joint-velocity figure of
episode 0 with and without latency matching (``benchmarks/out/toss_joint_velocity.png``), and a line per
run with its jitter (joint direction reversals per second in episode 0).

    .venv/bin/python benchmarks/deploy_success.py [--episodes 20] [--only cup_arrangement:ur5e:on ...]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from deploy.evaluation import RolloutConfig, ScriptedRunner, results_table, run_evaluation, success_table
from deploy.latency import CalibrationConfig, calibrate_latency
from deploy.pictures import jitter, joint_velocity_plot
from deploy.sim_arm import SimArm, SimArmConfig, SimLatencies
from umi_ops.artifacts import write_table_atomic

RUNS = ("cup_arrangement:ur5e:on", "cup_arrangement:franka:on", "dynamic_toss:ur5e:on", "dynamic_toss:ur5e:off",
        "dynamic_toss:franka:on", "dynamic_toss:franka:off", "box_lift:ur5e:on", "box_lift:franka:on")
OUT = Path(__file__).parent / "out"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--only", nargs="*", default=list(RUNS), help="task:robot:on|off")
    args = ap.parse_args()
    cals = {}
    rows, panels = [], []
    for spec in args.only:
        task, robot, lm = spec.split(":")
        if robot not in cals:
            arm = SimArm(SimArmConfig(robot=robot), SimLatencies())
            arm.connect()
            cals[robot] = calibrate_latency(arm, config=CalibrationConfig(duration_s=6.0))
        t0 = time.perf_counter()
        cfg = RolloutConfig(task=task, robot=robot, latency_matching=lm == "on")
        res = run_evaluation(cfg, args.episodes, [cals[robot]] * cfg.task_def.n_arms, ScriptedRunner())
        wall = time.perf_counter() - t0
        rows += [r.row for r in res]
        sim_s = sum(r.row["duration_s"] for r in res)
        print(f"{spec}: {sum(r.row['success'] for r in res)}/{len(res)} episodes, "
              f"{sum(r.row['objects_success'] for r in res)}/{sum(r.row['objects_total'] for r in res)} objects, "
              f"{jitter(res[0].qd, res[0].t, res[0].qd_max):.2f} joint reversals/s in episode 0, "
              f"{wall:.0f} s wall for {sim_s:.0f} s simulated",
              flush=True)
        if task == "dynamic_toss" and robot == "ur5e":
            panels.append((f"{task}, {robot}, latency matching {lm}, episode 0", res[0].t, res[0].qd, res[0].qd_max))
    print(success_table(rows))
    OUT.mkdir(exist_ok=True)
    write_table_atomic(results_table(rows), OUT / "deploy_success.parquet")
    if panels:
        print(f"wrote {joint_velocity_plot(panels, OUT / 'toss_joint_velocity.png')}")


if __name__ == "__main__":
    main()
