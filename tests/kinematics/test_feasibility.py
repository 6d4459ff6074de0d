"""Kinematic feasibility: IK reproduces poses, and reach, speed and table failures name the right step."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from umi_ops import se3
from umi_ops.config import GripperGeometry
from umi_ops.kinematics.feasibility import (
    DEFAULT_PLACEMENT,
    FeasibilityConfig,
    RobotPlacement,
    check_trajectory,
    forward_tcp,
)
from umi_ops.kinematics.robots import ROBOT_NAMES, TCP_SITE, build_arm_spec, build_model, robot_spec
from umi_ops.sim.tasks import get_task

ROBOTS = list(ROBOT_NAMES)


def _front_pose(robot: str) -> np.ndarray:
    """A TCP pose in front of the robot: 0.25 m ahead of the task centre, pointing forward and down."""
    yaw = DEFAULT_PLACEMENT.yaw
    fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    p = np.array([DEFAULT_PLACEMENT.x, DEFAULT_PLACEMENT.y, 0.0]) + 0.45 * fwd + np.array([0, 0, 0.15])
    z = fwd * math.cos(0.9) + np.array([0, 0, -math.sin(0.9)])  # approach, pitched 0.9 rad down
    x = np.cross(np.array([0.0, 0.0, 1.0]), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return se3.make_T(np.stack([x, y, z], axis=1), p)


def _small_path(robot: str, n: int = 30, dt: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    T0 = _front_pose(robot)
    s = np.linspace(0.0, 1.0, n)
    T = np.stack([T0 @ se3.make_T(Rotation.from_euler("z", 0.3 * si), np.array([0.05 * si, 0.0, 0.02 * si]))
                  for si in s])
    return T, np.arange(n) * dt


@pytest.mark.parametrize("robot", ROBOTS)
def test_models_compile_with_tcp_and_no_contacts_at_home(robot: str) -> None:
    spec = robot_spec(robot)
    model = build_model(robot)
    assert model.nq == spec.n_joints
    assert len(spec.v_max) == len(spec.a_max) == len(spec.home) == spec.n_joints
    data = mujoco.MjData(model)
    data.qpos[:] = spec.home
    mujoco.mj_kinematics(model, data)
    mujoco.mj_collision(model, data)
    assert data.ncon == 0
    T_flange_tcp = spec.mount.T_flange_tcp
    flange = data.body("flange")
    T_base_flange = se3.make_T(flange.xmat.reshape(3, 3), flange.xpos)
    tcp = data.site(TCP_SITE)
    assert np.allclose(T_base_flange @ T_flange_tcp, se3.make_T(tcp.xmat.reshape(3, 3), tcp.xpos), atol=1e-6)
    assert build_arm_spec(robot, visuals=True).compile().ngeom > model.ngeom  # render meshes kept for deploy


@pytest.mark.parametrize("robot", ROBOTS)
def test_small_path_is_feasible_and_fk_reproduces_it(robot: str) -> None:
    T, t = _small_path(robot)
    res = check_trajectory(robot, T, t)
    assert res.feasible, res.reason
    assert res.step is None and res.reason is None
    assert res.q.shape == (len(T), robot_spec(robot).n_joints) and np.all(np.isfinite(res.q))
    T_fk = forward_tcp(robot, res.q)
    assert np.max(np.linalg.norm(T_fk[:, :3, 3] - T[:, :3, 3], axis=1)) < 0.002
    assert np.max(np.degrees(se3.rotation_angle(T_fk[:, :3, :3], T[:, :3, :3]))) < 1.0
    assert 0 < res.max_velocity_fraction < 0.9


@pytest.mark.parametrize("robot", ROBOTS)
def test_leaving_reach_fails_at_that_step(robot: str) -> None:
    T0 = _front_pose(robot)
    far = T0.copy()
    base = DEFAULT_PLACEMENT
    d = T0[:3, 3] - np.array([base.x, base.y, 0.0])
    far[:3, 3] = np.array([base.x, base.y, 0.3]) + 1.2 * d / np.linalg.norm(d[:2]) * np.array([1, 1, 0])
    T = np.stack([T0] * 10 + [far] * 5 + [T0] * 10)
    res = check_trajectory(robot, T, np.arange(len(T)) * 0.1)
    assert not res.feasible
    assert res.step == 10
    assert res.reason is not None and "reach" in res.reason and robot in res.reason
    assert np.all(np.isfinite(res.q[:10])) and np.all(np.isnan(res.q[10:]))


@pytest.mark.parametrize("robot", ROBOTS)
def test_gliding_out_of_reach_is_reported_as_reach(robot: str) -> None:
    """Near the workspace edge joint speeds blow up a step or two before the pose leaves the reach;
    the reason names the reach first, and the step the arm could no longer follow."""
    T0 = _front_pose(robot)
    base = DEFAULT_PLACEMENT
    d = T0[:3, 3] - np.array([base.x, base.y, 0.0])
    u = d / np.linalg.norm(d[:2]) * np.array([1, 1, 0])
    T = np.stack([T0] * 5 + [se3.make_T(T0[:3, :3], T0[:3, 3] + 0.05 * k * u) for k in range(1, 16)])
    res = check_trajectory(robot, T, np.arange(len(T)) * 0.1)  # 0.5 m/s outwards
    assert not res.feasible and res.step is not None and res.step > 5
    assert res.reason is not None and ("leaves the reach" in res.reason or "out of reach:" in res.reason)


@pytest.mark.parametrize("robot", ROBOTS)
def test_too_fast_fails_on_velocity(robot: str) -> None:
    T0 = _front_pose(robot)
    n = 11  # a 60 degree turn about the approach axis in 1 s
    T = np.stack([T0 @ se3.make_T(Rotation.from_euler("z", math.radians(60) * i / (n - 1)), np.zeros(3))
                  for i in range(n)])
    t = np.arange(n) * 0.1
    assert check_trajectory(robot, T, t).feasible
    res = check_trajectory(robot, T, t, config=FeasibilityConfig(speed=10.0))
    assert not res.feasible
    # the speed-limited IK lags from step 1 on; the FR3 spreads the turn over joints 5 and 7 and stays
    # within tolerance for one more step
    assert res.step == 1 if robot == "ur5e" else res.step in (1, 2)
    assert res.reason is not None and "velocity" in res.reason and "10x" in res.reason
    assert res.max_velocity_fraction <= 0.9 + 1e-6  # the IK itself never exceeds the allowed fraction


@pytest.mark.parametrize("robot", ROBOTS)
def test_gripper_into_the_table_fails_on_table_collision(robot: str) -> None:
    base = DEFAULT_PLACEMENT
    fwd = np.array([math.cos(base.yaw), math.sin(base.yaw), 0.0])
    p = np.array([base.x, base.y, 0.0]) + 0.45 * fwd + np.array([0.0, 0.0, -0.01])
    x = np.cross(np.array([0.0, 0.0, 1.0]), fwd)
    R = np.stack([x, np.cross(np.array([0.0, 0.0, -1.0]), x), np.array([0.0, 0.0, -1.0])], axis=1)
    T_down = se3.make_T(R, p)
    T_above = se3.make_T(R, p + np.array([0.0, 0.0, 0.15]))
    ok = check_trajectory(robot, T_above[None], np.zeros(1))
    assert ok.feasible, ok.reason
    res = check_trajectory(robot, np.stack([T_above, T_down]), np.array([0.0, 1.0]))
    assert not res.feasible and res.step == 1
    assert res.reason is not None and "table" in res.reason
    off = check_trajectory(robot, np.stack([T_above, T_down]), np.array([0.0, 1.0]),
                           config=FeasibilityConfig(check_table_collision=False))
    assert off.feasible, off.reason


def test_placement_and_config_from_dict() -> None:
    p = RobotPlacement.from_dict({"x": 0.1, "y": -0.5, "yaw_deg": 90})
    T = p.T_world_base("franka")  # the FR3's front is its base x: facing +y means base x = world +y
    assert np.allclose(T[:3, 0], [0, 1, 0], atol=1e-9) and np.allclose(T[:3, 3], [0.1, -0.5, 0.0])
    with pytest.raises(ValueError, match="unknown keys"):
        RobotPlacement.from_dict({"pitch": 1.0})
    cfg = FeasibilityConfig.from_dict({"speed": 2.0, "mount": {"translation": [0, 0, 0.2]},
                                       "table": {"x_range": [-1, 1]}})
    assert cfg.speed == 2.0 and cfg.mount is not None and cfg.mount.translation == (0, 0, 0.2)
    with pytest.raises(ValueError, match="speed must be > 0"):
        FeasibilityConfig(speed=0.0)
    with pytest.raises(ValueError, match="unknown robot"):
        robot_spec("kuka")


def _demo(index: int) -> tuple[np.ndarray, np.ndarray, float]:
    task = get_task("cup_arrangement")
    plan = task.plan_demo(np.random.default_rng(index), index, 1, GripperGeometry().T_cam_tcp)
    traj = plan.trajectories[0]
    t = np.arange(0.0, traj.duration, 0.1)  # 10 Hz
    return traj.T_world_tcp(t), t, float(plan.info["turn"])


# Ground truth at the default placement, speed 1.0 and 0.5 (demo index -> feasible). The demonstrator shares
# the handle's turn between the grasp and the carry (umi_ops.sim.tasks.cup_arrangement), so at the deployment
# speed (0.5x) both arms follow every demo. At the demo's own speed the demos with the largest turns fail:
# - UR5e demos 2 and 4 (turns of 2.5 rad): the wrist (wrist_3) would turn faster than its limit;
# - FR3 demo 2: joint 1 runs into its limit at the end of the retreat.
_EXPECTED = {
    ("ur5e", 1.0): {0, 1, 3, 5, 6, 7}, ("ur5e", 0.5): set(range(8)),
    ("franka", 1.0): {0, 1, 3, 4, 5, 6, 7}, ("franka", 0.5): set(range(8)),
}
_PHYSICAL = ("cannot follow within the joint velocity limits", "out of reach", "joint limit", "collision")


@pytest.mark.parametrize("speed", [1.0, 0.5])
@pytest.mark.parametrize("robot", ROBOTS)
def test_default_placement_on_default_demos(robot: str, speed: float) -> None:
    """Ground-truth cup demos at the default placement: which ones pass, and that failures are physical.

    Every demo whose turn is under 2 rad passes; a failure is always mid-demo (the start pose is reachable)
    with a physical reason (speed within the joint limits, reach, joint limit, collision) that names the
    robot, and never a joint velocity spike (the IK is speed-limited: a spike would be a jump between
    IK branches).
    """
    cfg = FeasibilityConfig(speed=speed)
    feasible = set()
    for i in range(8):
        T, t, turn = _demo(i)
        res = check_trajectory(robot, T, t, config=cfg)
        assert res.max_velocity_fraction <= cfg.velocity_fraction + 1e-6, f"demo {i}"
        if res.feasible:
            feasible.add(i)
            continue
        assert abs(turn) > 2.0, f"demo {i} (turn {turn:.2f} rad): {res.reason}"
        assert res.step is not None and res.step > 0, f"demo {i}: {res.reason}"
        assert res.reason is not None and res.reason.startswith(f"{robot}: step {res.step}")
        assert any(p in res.reason for p in _PHYSICAL), f"demo {i}: {res.reason}"
        assert "exceeds" not in res.reason, f"demo {i}: a velocity spike: {res.reason}"
        assert np.all(np.isfinite(res.q[: res.step]))
    assert feasible == _EXPECTED[(robot, speed)]


def test_package_reexports_and_placement_helpers() -> None:
    import umi_ops.kinematics as kin

    assert kin.ROBOTS == ROBOT_NAMES and kin.check_trajectory is check_trajectory
    assert kin.default_placement("ur5e") == DEFAULT_PLACEMENT and kin.robot_spec("franka").n_joints == 7
    p = kin.RobotPlacement.from_xyz_yaw([0.1, -0.5, 0.02], 90.0)
    (x, y, z), yaw_deg = p.xyz_yaw()
    assert (x, y, z) == (0.1, -0.5, 0.02) and math.isclose(yaw_deg, 90.0)
    assert p == RobotPlacement.from_dict({"x": 0.1, "y": -0.5, "z": 0.02, "yaw_deg": 90.0})
    assert issubclass(kin.FeasibilityResult, object) and kin.FeasibilityConfig().speed == 1.0


def test_bimanual_default_placements_mirror_in_x() -> None:
    from umi_ops.kinematics import default_placement

    assert default_placement("franka") == default_placement("franka", arm=0, n_arms=1) == DEFAULT_PLACEMENT
    left, right = default_placement("ur5e", arm=0, n_arms=2), default_placement("ur5e", arm=1, n_arms=2)
    assert right == DEFAULT_PLACEMENT
    (x, y, z), yaw = left.xyz_yaw()
    assert math.isclose(x, -right.x) and y == right.y and z == right.z
    assert math.isclose(yaw, 180.0 - math.degrees(right.yaw))
    mirror = np.diag([-1.0, 1.0, 1.0, 1.0])  # world x -> -x
    T_l, T_r = left.T_world_base("ur5e"), right.T_world_base("ur5e")
    assert np.allclose(mirror @ T_r[:, 3], T_l[:, 3]) and np.allclose((mirror @ T_r)[:3, 2], T_l[:3, 2])
    with pytest.raises(ValueError, match="arm must be"):
        default_placement("ur5e", arm=2, n_arms=2)


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_joint_limits_read_without_compiling_are_the_compiled_models(name: str) -> None:
    from umi_ops.kinematics.robots import _LOADERS

    spec = robot_spec(name)
    model = _LOADERS[name]().compile()
    for j, lo, hi in zip(spec.joint_names, spec.q_min, spec.q_max, strict=True):
        assert bool(model.jnt_limited[model.joint(j).id]), j
        assert (lo, hi) == tuple(float(v) for v in model.joint(j).range), j
        assert lo < hi, j
