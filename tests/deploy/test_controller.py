"""The latency-matched controller against a fake arm and camera on a fake clock: capture times, proprio
interpolation, soft sync, send-ahead times, stale actions, and every safety check."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from deploy.controller import (
    ActionChunk,
    ControllerConfig,
    LatencyMatchedController,
    SafetyConfig,
    SafetyStop,
)
from tests.fixtures.deploy_fakes import FakeArm, FakeCamera, FakeClock, calibration
from umi_ops.policy.representation import actions_from_poses


@pytest.fixture
def fake_clock() -> FakeClock:
    return FakeClock(10.0)


def _one(clock: FakeClock, config: ControllerConfig | None = None, **cal: float
         ) -> tuple[LatencyMatchedController, FakeArm, FakeCamera]:
    arm, cam = FakeArm(clock), FakeCamera(clock)
    return LatencyMatchedController([arm], [cam], [calibration(**cal)], config), arm, cam


def _chunk(arm: FakeArm, t: np.ndarray) -> ActionChunk:
    """The fake arm's own trajectory at times t (Ta,): feasible by construction."""
    return ActionChunk(T_world_tcp=np.stack([arm.pose(x) for x in t])[None], width=np.array([[arm.width(x) for x in t]]))


def test_obs_capture_times_and_proprio_interpolated_exactly(fake_clock: FakeClock) -> None:
    fake_clock.t = 10.0037  # between camera frames and state samples
    ctl, arm, cam = _one(fake_clock, ControllerConfig(obs_horizon=3, obs_dt=0.1))
    obs = ctl.get_obs()
    r = obs.robots[0]
    true_cap = np.array([cam.capture_time(f.frame_idx) for f in r.frames])
    np.testing.assert_allclose(r.t_capture, true_cap, atol=1e-12)
    assert obs.t == pytest.approx(true_cap[-1]) and np.diff(r.t_capture) == pytest.approx([0.1, 0.1], abs=1 / 120)
    for k, t in enumerate(true_cap):  # proprio at the image capture time, not at the newest state
        np.testing.assert_allclose(r.T_world_tcp[k], arm.pose(t), atol=1e-12)
        assert r.gripper_width[k] == pytest.approx(arm.width(t), abs=1e-12)
    stale = arm.read_state()
    assert np.linalg.norm(stale.T_world_tcp[:3, 3] - r.T_world_tcp[-1, :3, 3]) > 0.005  # would be 120 ms off
    # at half speed the steps are twice as far apart on the clock: the history spans the same motion
    slow, _, _ = _one(fake_clock, ControllerConfig(obs_horizon=3, obs_dt=0.1, speed=0.5))
    assert np.diff(slow.get_obs().robots[0].t_capture) == pytest.approx([0.2, 0.2], abs=1 / 120)


def test_bimanual_soft_sync_picks_the_nearest_frame(fake_clock: FakeClock) -> None:
    arms = [FakeArm(fake_clock), FakeArm(fake_clock, p0=(-0.1, -0.2, 0.3))]
    cams = [FakeCamera(fake_clock, latency_s=0.12), FakeCamera(fake_clock, latency_s=0.15, phase_s=0.006)]
    ctl = LatencyMatchedController(arms, cams, [calibration(camera_s=0.12), calibration(camera_s=0.15)],
                                   ControllerConfig(obs_horizon=2))
    obs = ctl.get_obs()
    t0, t1 = obs.robots[0].t_capture, obs.robots[1].t_capture
    assert np.all(np.abs(t1 - t0) <= 0.5 / 60 + 1e-9)  # within half a frame of each other
    for k, t in enumerate(t1):
        np.testing.assert_allclose(obs.robots[1].T_world_tcp[k], arms[1].pose(t), atol=1e-12)
    assert obs.T_world_current.shape == (2, 4, 4)


@pytest.mark.parametrize("speed", [1.0, 0.5])
def test_actions_sent_ahead_by_each_latency_and_stale_ones_dropped(fake_clock: FakeClock, speed: float) -> None:
    ctl, arm, _ = _one(fake_clock, ControllerConfig(policy_dt=0.1, speed=speed), arm_s=0.1, gripper_s=0.08)
    obs = ctl.get_obs()
    fake_clock.t += 0.03  # inference time
    dt = 0.1 / speed
    t_meant = obs.t + dt * np.arange(8)
    (rep,) = ctl.act(_chunk(arm, t_meant), obs)
    now = fake_clock.t
    exp_pose = (t_meant - 0.1)[t_meant - 0.1 > now]
    exp_width = (t_meant - 0.08)[t_meant - 0.08 > now]
    np.testing.assert_allclose(rep.pose_times, exp_pose, atol=1e-12)
    np.testing.assert_allclose(rep.width_times, exp_width, atol=1e-12)
    assert rep.pose_dropped == 8 - len(exp_pose) >= 1 and rep.width_dropped == 8 - len(exp_width)
    (T_sent, t_sent), = arm.poses
    np.testing.assert_allclose(t_sent, exp_pose)
    np.testing.assert_allclose(T_sent, np.stack([arm.pose(t) for t in t_meant[t_meant - 0.1 > now]]), atol=1e-12)
    assert np.all(t_sent > now) and np.all(arm.widths[0][1] > now)


def test_all_stale_sends_only_the_last_step(fake_clock: FakeClock) -> None:
    ctl, arm, _ = _one(fake_clock, ControllerConfig(policy_dt=0.05))
    obs = ctl.get_obs()
    t_meant = obs.t + 0.05 * np.arange(3)
    fake_clock.t += 0.3  # a slow inference: the whole chunk is in the past
    (rep,) = ctl.act(_chunk(arm, t_meant), obs)
    assert rep.pose_times == pytest.approx([fake_clock.t + 0.05]) and rep.pose_dropped == 2
    np.testing.assert_allclose(arm.poses[0][0][0], arm.pose(t_meant[-1]))
    assert any(e.kind == "stale_actions" for e in ctl.events)


def test_without_latency_matching_streams_use_receive_times(fake_clock: FakeClock) -> None:
    ctl, arm, cam = _one(fake_clock, ControllerConfig(latency_matching=False))
    obs = ctl.get_obs()
    f = obs.robots[0].frames[-1]
    assert obs.t == f.t_receive and obs.t - cam.capture_time(f.frame_idx) == pytest.approx(0.12)
    t_meant = obs.t + 0.1 * np.arange(4)
    (rep,) = ctl.act(_chunk(arm, t_meant), obs)
    np.testing.assert_allclose(rep.pose_times, t_meant[t_meant > fake_clock.t])


def test_policy_action_round_trip(fake_clock: FakeClock) -> None:
    ctl, arm, _ = _one(fake_clock)
    obs = ctl.get_obs()
    t = obs.t + 0.1 * np.arange(4)
    T = np.stack([arm.pose(x) for x in t])[None]
    w = np.array([[arm.width(x) for x in t]])
    action = actions_from_poses(T, w, obs.T_world_current)  # (Ta, 10)
    chunk = ActionChunk.from_policy_action(action, obs)
    np.testing.assert_allclose(chunk.T_world_tcp, T, atol=1e-9)
    np.testing.assert_allclose(chunk.width, w)


def test_nan_and_non_rigid_actions_stop_and_never_reach_the_arm(fake_clock: FakeClock) -> None:
    for bad in ("nan", "scale"):
        ctl, arm, _ = _one(fake_clock)
        obs = ctl.get_obs()
        chunk = _chunk(arm, obs.t + 0.1 * np.arange(6))
        if bad == "nan":
            chunk.T_world_tcp[0, 4, 0, 3] = np.nan
        else:
            chunk.T_world_tcp[0, 4, :3, :3] *= 1.2
        (rep,) = ctl.act(chunk, obs)
        assert arm.poses == [] and arm.widths == [] and rep.rejected
        assert arm.stop_reason is not None and ctl.events[-1].kind == "non_finite"
        with pytest.raises(SafetyStop):
            ctl.get_obs()


def test_workspace_and_width_clamped(fake_clock: FakeClock) -> None:
    safety = SafetyConfig(workspace_lo=(-0.5, -0.5, 0.28), workspace_hi=(0.5, 0.5, 0.8), max_width=0.05,
                          max_tcp_speed=5.0)
    ctl, arm, _ = _one(fake_clock, ControllerConfig(safety=safety))
    obs = ctl.get_obs()
    chunk = _chunk(arm, obs.t + 0.1 * np.arange(8))
    chunk.T_world_tcp[0, 5:, 2, 3] = 0.2  # into the table margin
    chunk.width[0, 6:] = 0.09
    ctl.act(chunk, obs)
    T_sent = arm.poses[0][0]
    assert T_sent[:, 2, 3].min() == pytest.approx(0.28) and np.all(T_sent[:, :3, 3] <= 0.5)
    assert arm.widths[0][0].max() == pytest.approx(0.05)
    assert {e.kind for e in ctl.events} >= {"workspace", "width"} and arm.stop_reason is None


def test_too_fast_chunk_rejected(fake_clock: FakeClock) -> None:
    ctl, arm, _ = _one(fake_clock, ControllerConfig(safety=SafetyConfig(max_tcp_speed=0.5)))
    obs = ctl.get_obs()
    chunk = _chunk(arm, obs.t + 0.1 * np.arange(8))
    chunk.T_world_tcp[0, 6:, 0, 3] += 0.2  # 20 cm within 0.1 s: 2 m/s
    (rep,) = ctl.act(chunk, obs)
    assert arm.poses == [] and rep.rejected and "exceeds 0.5 m/s" in rep.rejected
    assert ctl.events[-1].kind == "speed" and arm.stop_reason is None
    (rep,) = ctl.act(_chunk(arm, obs.t + 0.1 * np.arange(8)), obs)  # a sane chunk goes through
    assert len(arm.poses) == 1 and rep.rejected is None


def test_camera_stall_stops_the_arm(fake_clock: FakeClock) -> None:
    ctl, arm, cam = _one(fake_clock, ControllerConfig(safety=SafetyConfig(stale_camera_s=0.3)))
    ctl.get_obs()
    cam.stall_at = fake_clock.t - 0.12  # nothing captured after what is in flight now
    fake_clock.t += 0.25
    obs = ctl.get_obs()  # 0.25 s - a frame: not yet stale
    fake_clock.t += 0.2
    with pytest.raises(SafetyStop, match="camera 0 stale"):
        ctl.get_obs()
    assert arm.stop_reason is not None and "camera 0 stale" in arm.stop_reason
    (rep,) = ctl.act(_chunk(arm, obs.t + 0.1 * np.arange(4)), obs)
    assert arm.poses == [] and rep.rejected


def test_latencies_come_from_the_latency_file(fake_clock: FakeClock, tmp_path: Path) -> None:
    path = calibration(arm_s=0.11, camera_s=0.12).write(tmp_path / "latency.json")
    arm, cam = FakeArm(fake_clock), FakeCamera(fake_clock)
    ctl = LatencyMatchedController.from_latency_files([arm], [cam], [path])
    obs = ctl.get_obs()
    (rep,) = ctl.act(_chunk(arm, obs.t + 0.1 * np.arange(8)), obs)
    assert rep.pose_times[-1] == pytest.approx(obs.t + 0.7 - 0.11)
    with pytest.raises(ValueError, match="franka"):
        LatencyMatchedController([arm], [cam], [dataclasses.replace(calibration(), robot="franka")])


def test_two_arm_chunk_that_brings_the_tcps_together_is_rejected(fake_clock: FakeClock) -> None:
    arms = [FakeArm(fake_clock), FakeArm(fake_clock, p0=(-0.1, -0.2, 0.3))]
    cams = [FakeCamera(fake_clock), FakeCamera(fake_clock)]
    ctl = LatencyMatchedController(arms, cams, [calibration(), calibration()],
                                   ControllerConfig(safety=SafetyConfig(max_tcp_speed=5.0, min_tcp_distance=0.1)))
    obs = ctl.get_obs()
    t = obs.t + 0.1 * np.arange(8)
    T = np.stack([np.stack([a.pose(x) for x in t]) for a in arms])
    w = np.array([[a.width(x) for x in t] for a in arms])
    T_bad = T.copy()
    T_bad[1, 5:, :3, 3] = T_bad[0, 5:, :3, 3] + [0.05, 0.0, 0.0]  # arm 1's TCP 5 cm from arm 0's
    reports = ctl.act(ActionChunk(T_world_tcp=T_bad, width=w), obs)
    assert all(r.rejected and "within 50 mm of each other at step 5" in r.rejected for r in reports)
    assert arms[0].poses == [] and arms[1].poses == [] and ctl.events[-1].kind == "arm_arm"
    ctl.act(ActionChunk(T_world_tcp=T, width=w), obs)  # apart: both go out
    assert len(arms[0].poses) == 1 and len(arms[1].poses) == 1
