"""The deploy stack on a Franka FR3 through franky-control against franky-sim, beside G's simulated FR3.

Starts ``python -m deploy.franky_server`` (own process session, stopped by pid), then prints:

1. the latencies measured through franky (``calibrate_franky``: the real protocol stack plus the simulator)
   next to those configured in and measured on G's simulated FR3 (``SimLatencies`` / ``calibrate_latency``);
2. the control-loop timing: one deployed control cycle (observation, scripted inference, scheduling) against
   its period, and the tracking error of a 0.5 Hz sinusoid with and without latency matching, for both
   backends (G's numbers from ``benchmarks/control_loop.py``'s functions); for franky also the simulator's
   1 kHz loop, the client's streaming loop and the state rate;
3. the success rate of the scripted cup_arrangement policy over N episodes, latency matched, through franky
   (``benchmarks/out/franky_deploy.parquet``).

    .venv/bin/python benchmarks/franky_deploy.py [--episodes 20] [--seconds 5]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
from control_loop import (  # G's measurements of its simulated arms (this folder)
    AMP,
    DT,
    FREQ,
    cycle_budget,
    run,
    sinusoid,
)

from deploy.controller import ControllerConfig, LatencyMatchedController, SafetyStop
from deploy.evaluation import RolloutConfig, ScriptedRunner, results_table, run_evaluation, setup_episode
from deploy.franky_backend import FRANKY_PLACEMENT, FrankyCell, calibrate_franky
from deploy.franky_server import FrankyServerConfig, franky_sim_server, free_loopback_host
from deploy.latency import CalibrationConfig, LatencyCalibration, calibrate_latency
from deploy.sim_arm import SimArm, SimArmConfig, SimLatencies
from deploy.tasks import get_deploy_task
from umi_ops.artifacts import write_table_atomic

OUT = Path(__file__).parent / "out"
KEYS = ("arm_s", "gripper_s", "camera_s", "proprio_s")


def franky_cycle(address: str, cal: LatencyCalibration, cycles: int = 12) -> dict[str, float]:
    """Median ms of each part of one deployed control cycle on franky (cup_arrangement, scripted)."""
    runner = ScriptedRunner()
    cfg = RolloutConfig(task="cup_arrangement", robot="franka", backend=address)
    world, ctl = setup_episode(cfg, 0, [cal], runner)
    parts: dict[str, list[float]] = {"observation": [], "images": [], "inference": [], "scheduling": []}
    policy, _ = runner.make(cfg.task_def, world, cfg)
    period = runner.steps_for(cfg) * runner.policy_dt / cfg.run_speed
    world.sleep(0.3)
    for _ in range(cycles):
        a = time.perf_counter()
        try:
            obs = ctl.get_obs()
        except SafetyStop as e:  # a loaded machine can starve the camera: say so, keep the cycles measured
            print(f"  franky control cycle stopped: {e}")
            break
        b = time.perf_counter()
        chunk = policy(obs)
        c = time.perf_counter()
        ctl.act(chunk, obs)
        d = time.perf_counter()
        for k, v in zip(parts, (b - a, 0.0, c - b, d - c), strict=True):
            parts[k].append(1e3 * v)
        world.sleep(period - (d - a))
    out = {k: float(np.median(v)) for k, v in parts.items()}
    out["period"] = 1e3 * period
    return out


def franky_tracking(address: str, cal: LatencyCalibration, seconds: float, matching: bool) -> dict[str, float]:
    """G's sinusoid-tracking run (benchmarks/control_loop.py ``run``) on the franky arm, in real time."""
    cell = FrankyCell.get(address, FRANKY_PLACEMENT)
    arm = cell.arm
    arm.move_to(get_deploy_task("cup_arrangement").start_pose(0))
    T0 = arm.read_state().T_world_tcp
    t0 = arm.clock() + 0.5

    x_des, policy = sinusoid(T0, t0)

    ctl = LatencyMatchedController([arm], [cell.camera], [cal], ControllerConfig(policy_dt=DT, latency_matching=matching))
    step_s = []
    while arm.clock() < t0 + seconds:
        a = time.perf_counter()
        try:
            ctl.step(policy)
        except SafetyStop as e:
            print(f"  franky tracking stopped: {e}")
            break
        b = time.perf_counter()
        step_s.append(b - a)
        arm.sleep(DT - (b - a))
    t, T, _, _ = arm.truth()
    m = (t > t0 + 1.0) & (t < t0 + seconds)
    rms = float(np.sqrt(np.mean((T[m, 0, 3] - x_des(t[m])) ** 2)))
    return {"step_ms": 1e3 * float(np.median(step_s)), "step_p95_ms": 1e3 * float(np.percentile(step_s, 95)),
            "rms_mm": 1e3 * rms}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=5.0, help="seconds of sinusoid tracking per run")
    args = ap.parse_args()

    sim_lat = SimLatencies()
    arm = SimArm(SimArmConfig(robot="franka"), sim_lat)
    arm.connect()
    sim_cal = calibrate_latency(arm, config=CalibrationConfig(duration_s=6.0))

    print(f"load average at the start: {', '.join(f'{v:.1f}' for v in os.getloadavg())} ({os.cpu_count()} CPUs)")
    host = free_loopback_host()
    OUT.mkdir(exist_ok=True)
    with franky_sim_server(FrankyServerConfig(host=host, port=0), log_path=OUT / "franky_server.log") as h:
        address = f"franky:{h.host}:{h.port}"
        try:
            cal = calibrate_franky(address, duration_s=6.0)
            print("latencies (ms): configured / measured on G's simulated FR3, measured through franky + franky-sim")
            print(f"{'':10} {'G config':>9} {'G meas.':>8} {'franky':>8}  how (franky)")
            for k in KEYS:
                print(f"{k:10} {getattr(sim_lat, k) * 1e3:9.1f} {getattr(sim_cal, k) * 1e3:8.1f} "
                      f"{getattr(cal, k) * 1e3:8.1f}  {cal.method[k]}")
            print(f"franky: camera p05-p95 {cal.details['camera_p05_s'] * 1e3:.2f}-{cal.details['camera_p95_s'] * 1e3:.2f} ms,"
                  f" arm xcorr peak {cal.details['xcorr_peak_arm']:.4f}, {cal.details['n_states']:.0f} states")

            print("\ncontrol cycle (cup_arrangement, scripted), median ms")
            print(f"{'backend':16} {'obs ms':>7} {'infer ms':>9} {'send ms':>8} {'cycle ms':>9} {'period ms':>9}")
            g = cycle_budget("franka", ScriptedRunner())
            f = franky_cycle(address, cal)
            for name, r in (("G sim franka", g), ("franky", f)):
                total = r["observation"] + r["images"] + r["inference"] + r["scheduling"]
                print(f"{name:16} {r['observation']:7.2f} {r['inference']:9.2f} {r['scheduling']:8.2f} {total:9.2f} "
                      f"{r['period']:9.0f}")

            print(f"\nsinusoid tracking ({AMP * 1e3:.0f} mm at {FREQ} Hz, {args.seconds:g} s)")
            print(f"{'backend':16} {'matching':8} {'step ms':>8} {'p95 ms':>7} {'x RMS mm':>9}")
            for matching in (True, False):
                r = run("franka", args.seconds, matching)
                print(f"{'G sim franka':16} {matching!s:8} {r['step_ms']:8.2f} {r['step_p95_ms']:7.2f} {r['rms_mm']:9.2f}")
            for matching in (True, False):
                r = franky_tracking(address, cal, args.seconds, matching)
                print(f"{'franky':16} {matching!s:8} {r['step_ms']:8.2f} {r['step_p95_ms']:7.2f} {r['rms_mm']:9.2f}")

            t0 = time.perf_counter()
            cfg = RolloutConfig(task="cup_arrangement", robot="franka", backend=address, latency_matching=True)
            res = run_evaluation(cfg, args.episodes, [cal], ScriptedRunner(),
                                 progress=lambda e, row: print(f"  episode {e}: {'ok' if row['success'] else 'FAILED'} "
                                                               f"{row['detail']} {row['stop_reason']}", flush=True))
            wall = time.perf_counter() - t0
            rows = [r.row for r in res]
            ok = sum(r["success"] for r in rows)
            print(f"\ncup_arrangement through franky, latency matched: {ok}/{len(rows)} episodes "
                  f"({100.0 * ok / len(rows):.0f} %), {wall:.0f} s wall")
            write_table_atomic(results_table(rows), OUT / "franky_deploy.parquet")

            cell = FrankyCell._open[address]
            st = cell.scene.request("stats")
            dt = np.array(cell.arm.loop_dt)
            dt = dt[dt < 1.0]  # without the pauses of the set-up motions between episodes
            n_states = len(cell.arm.state_history(1.0))
            print("\nfranky timing on this machine")
            print(f"simulator 1 kHz loop: {st['tick_hz']:.1f} Hz achieved, tick period p50 {st['tick_dt_p50_ms']:.3f} ms, "
                  f"p99 {st['tick_dt_p99_ms']:.2f} ms, max {st['tick_dt_max_ms']:.1f} ms, {st['late_ticks']} of "
                  f"{st['ticks']} ticks > 2 ms; tick compute p50 {st['tick_busy_p50_ms']:.3f} ms, "
                  f"p99 {st['tick_busy_p99_ms']:.2f} ms")
            print(f"client streaming loop ({cell.arm.config.stream_hz:g} Hz): period p50 {np.median(dt) * 1e3:.2f} ms, "
                  f"p99 {np.percentile(dt, 99) * 1e3:.2f} ms, max {dt.max() * 1e3:.1f} ms; states received in the "
                  f"last second: {n_states}")
            print(f"commands: client {cell.arm.commands}; server {st['counts']}")
            print(f"load average at the end: {', '.join(f'{v:.1f}' for v in os.getloadavg())}")
        finally:
            FrankyCell.close_all()


if __name__ == "__main__":
    main()
