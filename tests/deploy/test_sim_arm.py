"""The simulated arm: compiles and steps, executes scheduled targets exactly its hidden latency late, keeps its
joint limits, and delivers camera frames late, in order, without their capture time."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from deploy.arm import Arm, Camera
from deploy.sim_arm import SimArm, SimArmConfig, SimLatencies
from deploy.trajectory import PoseTrajectory, interp_pose
from umi_ops import se3


@pytest.fixture(scope="module")
def ur5e() -> SimArm:
    arm = SimArm(SimArmConfig(robot="ur5e"), SimLatencies(arm_s=0.1, gripper_s=0.08, proprio_s=0.004))
    arm.connect()
    return arm


def test_interp_pose_matches_scipy_slerp() -> None:
    R = Rotation.from_rotvec([[0.1, -0.4, 0.2], [1.2, 0.3, -2.0]])
    T0, T1 = se3.make_T(R[0], np.array([0.1, 0.2, 0.3])), se3.make_T(R[1], np.array([-0.2, 0.0, 0.5]))
    for s in (0.0, 0.3, 0.77, 1.0):
        T = interp_pose(T0, T1, s)
        np.testing.assert_allclose(T[:3, :3], Slerp([0, 1], R)(s).as_matrix(), atol=1e-12)
        np.testing.assert_allclose(T[:3, 3], (1 - s) * T0[:3, 3] + s * T1[:3, 3], atol=1e-12)


def test_trajectory_schedule_keeps_history_and_replaces_the_future() -> None:
    traj = PoseTrajectory(np.eye(4), 0.0)
    T = np.repeat(np.eye(4)[None], 2, 0)
    T[:, 0, 3] = [1.0, 2.0]
    assert traj.schedule(T, np.array([0.5, 2.0]), now=1.0) == 1  # the first is in the past
    assert traj.sample(0.5)[0, 3] == 0.0  # history before now unchanged
    assert traj.sample(1.5)[0, 3] == pytest.approx(1.0)  # from the pose at now (0) to 2 at t=2
    T2 = np.repeat(np.eye(4)[None], 1, 0)
    T2[0, 0, 3] = -1.0
    assert traj.schedule(T2, np.array([3.0]), now=1.5) == 1
    assert traj.sample(1.5)[0, 3] == pytest.approx(1.0) and traj.sample(3.5)[0, 3] == -1.0
    assert traj.sample(2.0)[0, 3] == pytest.approx(1.0 - 2.0 / 3.0)  # a third of the way from 1 to -1


@pytest.mark.parametrize("robot", ["ur5e", "franka"])
def test_compiles_and_steps_without_warnings(robot: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        arm = SimArm(SimArmConfig(robot=robot))
        arm.connect()
        assert isinstance(arm, Arm) and isinstance(arm, Camera)
        arm.sleep(0.05)
    assert arm.clock() == pytest.approx(0.05)
    assert all(w.number == 0 for w in arm.data.warning)
    s = arm.read_state()
    assert s.q.shape == (len(arm.spec.joint_names),) and np.all(np.isfinite(s.T_world_tcp))
    np.testing.assert_allclose(s.T_base_tcp, se3.inv(arm.T_world_base) @ s.T_world_tcp)


def test_execution_is_delayed_by_the_hidden_latency(ur5e: SimArm) -> None:
    arm = ur5e
    t0 = arm.clock()
    T0 = arm.read_state().T_world_tcp
    ts = t0 + np.arange(0.2, 2.5, 0.01)
    T = np.repeat(T0[None], len(ts), 0)
    T[:, 0, 3] += 0.02 * np.sin(2 * np.pi * (ts - ts[0]))
    w = 0.05 + 0.02 * np.sin(2 * np.pi * (ts - ts[0]))
    assert arm.schedule_waypoints(T, ts) == len(ts)
    assert arm.schedule_gripper(w, ts) == len(ts)
    arm.sleep(2.6)
    t, TT, width, _ = arm.truth()
    m = (t > ts[0] + 0.3) & (t < ts[-1])
    x_cmd_delayed = np.interp(t[m] - 0.1, ts, T[:, 0, 3])
    assert np.max(np.abs(TT[m, 0, 3] - x_cmd_delayed)) < 1e-6  # kinematic tracking: exactly 100 ms late
    assert np.max(np.abs(width[m] - np.interp(t[m] - 0.08, ts, w))) < 1e-9
    s = arm.read_state()
    assert s.t_measured is not None and s.t_receive - s.t_measured == pytest.approx(0.004, abs=1e-9)


def test_joint_velocity_and_acceleration_limits(ur5e: SimArm) -> None:
    arm = ur5e
    t_start = arm.clock()
    T_far = arm.read_state().T_world_tcp.copy()
    T_far[:3, 3] += [0.15, 0.1, 0.1]  # a 21 cm jump asked within one tick
    arm.schedule_waypoints(T_far[None], np.array([arm.clock() + 0.002]))
    arm.sleep(1.5)
    t, TT, _, q = arm.truth()
    m = t >= t_start
    v = np.diff(q[m], axis=0) * arm.config.control_hz
    a = np.diff(v, axis=0) * arm.config.control_hz
    assert np.all(np.abs(v) <= np.array(arm.spec.v_max) + 1e-9)
    assert np.all(np.abs(a) <= np.array(arm.spec.a_max) + 1e-6)
    assert np.linalg.norm(TT[-1, :3, 3] - T_far[:3, 3]) < 1e-3  # and it gets there


def test_camera_frames_arrive_late_in_order_without_capture_time() -> None:
    lat = SimLatencies(camera_s=0.135, camera_jitter_s=0.012, camera_jitter_max_s=0.035, seed=3)
    arm = SimArm(SimArmConfig(robot="ur5e", camera_fps=60.0), lat)
    arm.connect()
    assert arm.read_camera() is None
    arm.sleep(2.0)
    frames = arm.recent_frames(1000)
    assert len(frames) > 90 and "capture" not in {f.name for f in dataclasses.fields(frames[0])}
    idx = [f.frame_idx for f in frames]
    assert idx == sorted(idx) and np.all(np.diff([f.t_receive for f in frames]) >= 0)
    lats = np.array([f.t_receive - arm.true_capture_time(f.frame_idx) for f in frames])
    assert np.all(lats >= 0.1 - 1e-9) and np.all(lats <= 0.17 + 1e-9) and np.std(lats) > 0.003
    np.testing.assert_allclose([f.displayed_time for f in frames], [arm.true_capture_time(i) for i in idx])
    arm.stall_camera(arm.clock())
    last = arm.read_camera()
    arm.sleep(0.5)
    assert last is not None and arm.read_camera() is not None
    assert arm.read_camera().frame_idx <= last.frame_idx + 10  # only those in flight at the stall arrived


@pytest.mark.parametrize("robot", ["ur5e", "franka"])
def test_teleported_arm_holds_its_pose(robot: str) -> None:
    """Put at a start pose close to the base (a recorded demo's; the FR3's elbow near its limit there), the arm
    stays put: its null space is pulled towards its start configuration, not towards home (which drove the FR3's
    elbow into its limit and the TCP 36 mm off within half a second)."""
    T = np.array([[0.985201, 0.082795, -0.150078, 0.057214],
                  [0.168512, -0.627992, 0.759757, -0.131261],
                  [-0.031344, -0.773803, -0.63265, 0.248591],
                  [0.0, 0.0, 0.0, 1.0]])
    T[:3, :3] = Rotation.from_matrix(T[:3, :3]).as_matrix()  # re-orthonormalized after rounding
    arm = SimArm(SimArmConfig(robot=robot))
    arm.connect()
    assert arm.teleport(T) < 1e-3
    arm.sleep(0.5)
    drift = np.linalg.norm(arm.read_state().T_world_tcp[:3, 3] - T[:3, 3])
    assert drift < 1e-3, f"{robot} drifted {drift * 1000:.1f} mm from its start pose"
