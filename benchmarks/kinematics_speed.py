"""Speed of the kinematic feasibility check on the 8 default cup_arrangement demos (10 Hz ground truth).

Prints, per robot: model build time (once per robot/placement, cached), seconds of checking per
episode-second and per step, and how many demos are feasible at the default placement, at speed
1.0 and 0.5 (with the reasons of the failures).
Run: ``python benchmarks/kinematics_speed.py``.
"""

from __future__ import annotations

import time

import numpy as np

from umi_ops.config import GripperGeometry
from umi_ops.kinematics.feasibility import FeasibilityConfig, check_trajectory
from umi_ops.kinematics.robots import ROBOT_NAMES
from umi_ops.sim.tasks import get_task


def main() -> None:
    task = get_task("cup_arrangement")
    demos = []
    for i in range(8):
        traj = task.plan_demo(np.random.default_rng(i), i, 1, GripperGeometry().T_cam_tcp).trajectories[0]
        t = np.arange(0.0, traj.duration, 0.1)
        demos.append((traj.T_world_tcp(t), t))
    n_steps = sum(len(t) for _, t in demos)
    seconds = sum(float(t[-1] - t[0]) for _, t in demos)
    print(f"{len(demos)} demos, {n_steps} steps, {seconds:.1f} episode-seconds at 10 Hz")
    for robot in ROBOT_NAMES:
        t0 = time.perf_counter()
        check_trajectory(robot, demos[0][0][:1], demos[0][1][:1])  # builds and caches the model
        t_build = time.perf_counter() - t0
        for speed in (1.0, 0.5):
            cfg = FeasibilityConfig(speed=speed)
            t0 = time.perf_counter()
            results = [check_trajectory(robot, T, t, config=cfg) for T, t in demos]
            dt = time.perf_counter() - t0
            n_ok = sum(r.feasible for r in results)
            per_ep = [f"{r.attempts}" for r in results]
            print(f"{robot:7s} speed {speed:g}x | model build {t_build:.2f} s | check {dt:.2f} s total, "
                  f"{dt / seconds * 1000:.1f} ms per episode-second, {dt / n_steps * 1000:.2f} ms per step (incl. "
                  f"retries on other IK branches) | feasible {n_ok}/{len(demos)} | branches tried per demo "
                  f"{','.join(per_ep)}")
            for i, r in enumerate(results):
                if not r.feasible:
                    print(f"    demo {i}: {r.reason}")

if __name__ == "__main__":
    main()
