"""Control-loop timing on this machine: the latency-matched controller driving the simulated arm.

Prints, per robot, the wall time of one controller step (observation + timestamped send, no policy
inference) and of one simulated second of the arm (500 Hz joint tracking), and the tracking error of a
0.5 Hz sinusoid with and without latency matching.

Then the time budget of one control cycle of a deployed task (cup_arrangement in the simulated work cell):
observation assembly, image fetch, policy inference, scheduling, against the cycle's period
(``steps_per_inference`` policy steps at 10 Hz, at the task's speed). The image fetch is the simulator
rendering the wrist fisheye (a real camera delivers frames for free); inference is the scripted policy
and, with ``--checkpoint DIR``, the learned one.

    .venv/bin/python benchmarks/control_loop.py [--seconds 5] [--checkpoint umi_data/checkpoints/demo_cup]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

from deploy.controller import ActionChunk, ControllerConfig, LatencyMatchedController, Observation
from deploy.evaluation import PolicyRunner, RolloutConfig, ScriptedRunner, setup_episode
from deploy.latency import CalibrationConfig, calibrate_latency
from deploy.sim_arm import SimArm, SimArmConfig, SimLatencies

DT, TA, AMP, FREQ = 0.1, 8, 0.03, 0.5


def sinusoid(T0: np.ndarray, t0: float) -> tuple[Callable[[np.ndarray], np.ndarray], Callable[[Observation], ActionChunk]]:
    """The tracking target (``AMP`` along x at ``FREQ`` from ``t0``, about pose ``T0``) and a policy that
    commands it: ``(x_des(t), policy(obs))``."""

    def x_des(t: np.ndarray) -> np.ndarray:
        return T0[0, 3] + AMP * np.sin(2 * np.pi * FREQ * np.maximum(t - t0, 0.0))

    def policy(obs: Observation) -> ActionChunk:
        t = obs.t + DT * np.arange(TA)
        T = np.repeat(T0[None], TA, axis=0)
        T[:, 0, 3] = x_des(t)
        return ActionChunk(T_world_tcp=T[None], width=np.full((1, TA), 0.05))

    return x_des, policy


def run(robot: str, seconds: float, matching: bool) -> dict[str, float]:
    lat = SimLatencies(seed=1)
    cal_arm = SimArm(SimArmConfig(robot=robot), lat)
    cal_arm.connect()
    cal = calibrate_latency(cal_arm, config=CalibrationConfig(duration_s=3.0))
    arm = SimArm(SimArmConfig(robot=robot), lat)
    arm.connect()
    T0 = arm.read_state().T_world_tcp
    t0 = arm.clock() + 0.5

    x_des, policy = sinusoid(T0, t0)

    ctl = LatencyMatchedController([arm], [arm], [cal], ControllerConfig(policy_dt=DT, latency_matching=matching))
    arm.sleep(0.3)
    step_s, sim_s, sim_t = [], 0.0, 0.0
    while arm.clock() < t0 + seconds:
        a = time.perf_counter()
        ctl.step(policy)
        b = time.perf_counter()
        arm.sleep(DT)
        step_s.append(b - a)
        sim_s += time.perf_counter() - b
        sim_t += DT
    t, T, _, _ = arm.truth()
    m = t > t0 + 1.0
    rms = float(np.sqrt(np.mean((T[m, 0, 3] - x_des(t[m])) ** 2)))
    return {"step_ms": 1e3 * float(np.median(step_s)), "step_p95_ms": 1e3 * float(np.percentile(step_s, 95)),
            "sim_s_per_s": sim_s / sim_t, "rms_mm": 1e3 * rms}


def cycle_budget(robot: str, runner: PolicyRunner, cycles: int = 12) -> dict[str, float]:
    """Median ms of each part of one deployed control cycle (cup_arrangement, scripted or learned)."""
    cal_arm = SimArm(SimArmConfig(robot=robot), SimLatencies(seed=1))
    cal_arm.connect()
    cal = calibrate_latency(cal_arm, config=CalibrationConfig(duration_s=3.0))
    cfg = RolloutConfig(task="cup_arrangement", robot=robot)
    world, ctl = setup_episode(cfg, 0, [cal], runner, render=runner.needs_images)
    parts: dict[str, list[float]] = {"observation": [], "images": [], "inference": [], "scheduling": []}
    try:
        policy, _ = runner.make(cfg.task_def, world, cfg)
        period = runner.steps_for(cfg) * runner.policy_dt / cfg.run_speed
        world.sleep(0.3)
        for _ in range(cycles):
            a = time.perf_counter()
            obs = ctl.get_obs()
            b = time.perf_counter()
            if runner.needs_images:
                for r in obs.robots:
                    for f in r.frames:
                        f.get_image()
            c = time.perf_counter()
            chunk = policy(obs)
            d = time.perf_counter()
            ctl.act(chunk, obs)
            e = time.perf_counter()
            for k, v in zip(parts, (b - a, c - b, d - c, e - d), strict=True):
                parts[k].append(1e3 * v)
            world.sleep(period)
    finally:
        world.close()
    out = {k: float(np.median(v)) for k, v in parts.items()}
    out["period"] = 1e3 * period
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--checkpoint", default=None, help="a trained checkpoint folder, to time learned inference")
    args = ap.parse_args()
    runners: list[PolicyRunner] = [ScriptedRunner()]
    if args.checkpoint:
        from deploy.learned import LearnedRunner

        runners.append(LearnedRunner(args.checkpoint))
    print(f"{'robot':7} {'policy':28} {'obs ms':>7} {'images ms':>9} {'infer ms':>9} {'send ms':>8} "
          f"{'cycle ms':>9} {'period ms':>9}")
    for robot in ("ur5e", "franka"):
        for runner in runners:
            r = cycle_budget(robot, runner)
            total = r["observation"] + r["images"] + r["inference"] + r["scheduling"]
            print(f"{robot:7} {runner.name:28} {r['observation']:7.2f} {r['images']:9.1f} {r['inference']:9.1f} "
                  f"{r['scheduling']:8.2f} {total:9.1f} {r['period']:9.0f}")
    print(f"{'robot':7} {'matching':8} {'step ms':>8} {'p95 ms':>7} {'sim s/s':>8} {'x RMS mm':>9}")
    for robot in ("ur5e", "franka"):
        for matching in (True, False):
            r = run(robot, args.seconds, matching)
            print(f"{robot:7} {matching!s:8} {r['step_ms']:8.2f} {r['step_p95_ms']:7.2f} {r['sim_s_per_s']:8.3f} "
                  f"{r['rms_mm']:9.2f}")


if __name__ == "__main__":
    main()
