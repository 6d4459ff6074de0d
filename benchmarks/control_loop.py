"""Control-loop timing on this machine: the latency-matched controller driving the simulated arm.

Prints, per robot, the wall time of one controller step (observation + timestamped send, no policy
inference) and of one simulated second of the arm (500 Hz joint tracking), and the tracking error of a
0.5 Hz sinusoid with and without latency matching.

    .venv/bin/python benchmarks/control_loop.py [--seconds 5]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from deploy.controller import ActionChunk, ControllerConfig, LatencyMatchedController, Observation
from deploy.latency import CalibrationConfig, calibrate_latency
from deploy.sim_arm import SimArm, SimArmConfig, SimLatencies

DT, TA, AMP, FREQ = 0.1, 8, 0.03, 0.5


def run(robot: str, seconds: float, matching: bool) -> dict[str, float]:
    lat = SimLatencies(seed=1)
    cal_arm = SimArm(SimArmConfig(robot=robot), lat)
    cal_arm.connect()
    cal = calibrate_latency(cal_arm, config=CalibrationConfig(duration_s=3.0))
    arm = SimArm(SimArmConfig(robot=robot), lat)
    arm.connect()
    T0 = arm.read_state().T_world_tcp
    t0 = arm.clock() + 0.5

    def x_des(t: np.ndarray) -> np.ndarray:
        return T0[0, 3] + AMP * np.sin(2 * np.pi * FREQ * np.maximum(t - t0, 0.0))

    def policy(obs: Observation) -> ActionChunk:
        t = obs.t + DT * np.arange(TA)
        T = np.repeat(T0[None], TA, axis=0)
        T[:, 0, 3] = x_des(t)
        return ActionChunk(T_world_tcp=T[None], width=np.full((1, TA), 0.05))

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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=5.0)
    args = ap.parse_args()
    print(f"{'robot':7} {'matching':8} {'step ms':>8} {'p95 ms':>7} {'sim s/s':>8} {'x RMS mm':>9}")
    for robot in ("ur5e", "franka"):
        for matching in (True, False):
            r = run(robot, args.seconds, matching)
            print(f"{robot:7} {matching!s:8} {r['step_ms']:8.2f} {r['step_p95_ms']:7.2f} {r['sim_s_per_s']:8.3f} "
                  f"{r['rms_mm']:9.2f}")


if __name__ == "__main__":
    main()
