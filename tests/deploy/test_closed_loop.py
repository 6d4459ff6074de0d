"""The controller on the simulated arm: calibrated latency matching tracks a commanded motion far better, in
time-aligned terms, than commanding for "now"; a camera stall stops the simulated arm."""

from __future__ import annotations

import numpy as np
import pytest

from deploy.controller import ActionChunk, ControllerConfig, LatencyMatchedController, Observation, SafetyStop
from deploy.latency import CalibrationConfig, LatencyCalibration, calibrate_latency
from deploy.sim_arm import SimArm, SimArmConfig, SimLatencies

LAT = SimLatencies(arm_s=0.1, gripper_s=0.09, camera_s=0.135, proprio_s=0.004, seed=1)
AMP, FREQ, DT, TA = 0.03, 0.5, 0.1, 8


@pytest.fixture(scope="module")
def calibrated() -> LatencyCalibration:
    arm = SimArm(SimArmConfig(robot="ur5e"), LAT)
    arm.connect()
    return calibrate_latency(arm, config=CalibrationConfig(duration_s=3.0))


def _track(cal: LatencyCalibration, matching: bool, seconds: float = 5.0) -> tuple[float, float, float]:
    """Run a time-indexed scripted policy (TCP x and width sinusoids, as functions of the time the observation
    says it is) through the controller; returns the RMS error of the true TCP x (m) and width (m) against the
    desired values at the same true time, and the largest joint speed as a fraction of the limit."""
    arm = SimArm(SimArmConfig(robot="ur5e"), LAT)
    arm.connect()
    T0 = arm.read_state().T_world_tcp
    t0 = arm.clock() + 0.5

    def x_des(t: np.ndarray) -> np.ndarray:
        return T0[0, 3] + AMP * np.sin(2 * np.pi * FREQ * np.maximum(t - t0, 0.0))

    def w_des(t: np.ndarray) -> np.ndarray:
        return 0.05 + 0.02 * np.sin(2 * np.pi * FREQ * np.maximum(t - t0, 0.0))

    def policy(obs: Observation) -> ActionChunk:
        t = obs.t + DT * np.arange(TA)
        T = np.repeat(T0[None], TA, axis=0)
        T[:, 0, 3] = x_des(t)
        return ActionChunk(T_world_tcp=T[None], width=w_des(t)[None])

    ctl = LatencyMatchedController([arm], [arm], [cal], ControllerConfig(policy_dt=DT, latency_matching=matching))
    arm.sleep(0.3)  # the first frames arrive
    while arm.clock() < t0 + seconds:
        ctl.step(policy)
        arm.sleep(DT)
    assert not [e for e in ctl.events if e.action in ("rejected", "stopped")]
    t, T, w, q = arm.truth()
    m = t > t0 + 1.0
    ex = T[m, 0, 3] - x_des(t[m])
    ew = w[m] - w_des(t[m])
    v = np.abs(np.diff(q, axis=0)) * arm.config.control_hz / np.array(arm.spec.v_max)
    return float(np.sqrt(np.mean(ex**2))), float(np.sqrt(np.mean(ew**2))), float(v.max())


def test_latency_matching_tracks_much_better(calibrated: LatencyCalibration) -> None:
    x_on, w_on, v_on = _track(calibrated, True)
    x_off, w_off, v_off = _track(calibrated, False)
    print(f"TCP x RMS error: matched {x_on * 1000:.2f} mm, unmatched {x_off * 1000:.2f} mm; width RMS error: "
          f"matched {w_on * 1000:.2f} mm, unmatched {w_off * 1000:.2f} mm; peak joint speed {v_on:.2f} / {v_off:.2f}")
    assert x_on < 1e-3 and w_on < 1e-3
    assert x_off > 5 * x_on and w_off > 5 * w_on


def test_camera_stall_stops_the_simulated_arm(calibrated: LatencyCalibration) -> None:
    arm = SimArm(SimArmConfig(robot="ur5e"), LAT)
    arm.connect()
    T0 = arm.read_state().T_world_tcp

    def hold(obs: Observation) -> ActionChunk:
        return ActionChunk(T_world_tcp=np.repeat(T0[None, None], TA, axis=1), width=np.full((1, TA), 0.05))

    ctl = LatencyMatchedController([arm], [arm], [calibrated], ControllerConfig())
    arm.sleep(0.3)
    ctl.step(hold)
    arm.stall_camera(arm.clock())
    with pytest.raises(SafetyStop, match="camera 0 stale"):
        for _ in range(20):
            arm.sleep(DT)
            ctl.step(hold)
    assert arm.stop_reason is not None and "stale" in arm.stop_reason
    assert arm.clock() < 0.3 + 0.5 + 0.135 + 0.035 + 2 * DT  # stopped within the threshold plus a cycle
    assert arm.schedule_waypoints(T0[None], np.array([arm.clock() + 0.1])) == 0  # refuses new targets
