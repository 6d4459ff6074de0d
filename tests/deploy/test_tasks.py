"""The simulated work cell and its tasks: every scene compiles and steps without warnings, the scripted policy
succeeds on a short rollout per task and robot, latency matching matters for tossing, and moving the robot
base during an episode does not change the outcome of a relative (re-perceiving) policy."""

from __future__ import annotations

import warnings

import mujoco
import numpy as np
import pytest

from deploy.evaluation import RolloutConfig, ScriptedRunner, run_episode
from deploy.latency import CalibrationConfig, LatencyCalibration, calibrate_latency
from deploy.sim_arm import SimArm, SimArmConfig, SimLatencies
from deploy.sim_world import TABLE, SimWorld
from deploy.tasks import DEPLOY_TASKS, get_deploy_task
from umi_ops.kinematics.robots import ROBOT_NAMES


@pytest.fixture(scope="module")
def calibrations() -> dict[str, LatencyCalibration]:
    out = {}
    for robot in ROBOT_NAMES:
        arm = SimArm(SimArmConfig(robot=robot), SimLatencies())
        arm.connect()
        out[robot] = calibrate_latency(arm, config=CalibrationConfig(duration_s=3.0))
    return out


@pytest.mark.parametrize("task_name", sorted(DEPLOY_TASKS))
@pytest.mark.parametrize("robot", ROBOT_NAMES)
def test_every_scene_compiles_and_steps_without_warnings(task_name: str, robot: str) -> None:
    task = get_deploy_task(task_name)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        world = SimWorld(task.sim_task, task.grippables,
                         [SimArmConfig(robot=robot, placement=task.placement(robot, 0))], [SimLatencies()])
        try:
            world.arms[0].teleport(task.start_pose(0))
            world.reset(task.sample_objects(np.random.default_rng(0)))
            world.sleep(0.5)
            assert all(int(w.number) == 0 for w in world.data.warning), \
                [mujoco.mjtWarning(i).name for i, w in enumerate(world.data.warning) if w.number]
            frame = world.arms[0].read_camera()
            assert frame is not None and frame.scene is not None
            assert set(frame.scene) == {*task.sim_task.object_names, TABLE}
            # objects rest where they were put: nothing falls through the table or jumps
            for name, T in world.object_poses().items():
                assert T[2, 3] > -0.5, f"{name} fell"
        finally:
            world.close()


@pytest.mark.e2e  # closed-loop episodes in the simulator
@pytest.mark.parametrize("robot", ROBOT_NAMES)
def test_scripted_cup_arrangement_succeeds(robot: str, calibrations: dict[str, LatencyCalibration]) -> None:
    r = run_episode(RolloutConfig(task="cup_arrangement", robot=robot), 0, [calibrations[robot]], ScriptedRunner())
    assert r.row["success"], r.row["detail"]
    assert r.row["objects_total"] == 1 and r.row["stop_reason"] == ""
    assert any("grasped cup" in e for _, e in r.events) and any("released cup" in e for _, e in r.events)
    # the arm stayed within its velocity limits
    assert np.abs(r.qd).max(axis=0).max() <= np.max(r.qd_max) * 1.001


@pytest.mark.e2e  # closed-loop episodes in the simulator
@pytest.mark.parametrize("robot", ROBOT_NAMES)
def test_scripted_dynamic_toss_rollout(robot: str, calibrations: dict[str, LatencyCalibration]) -> None:
    r = run_episode(RolloutConfig(task="dynamic_toss", robot=robot), 0, [calibrations[robot]], ScriptedRunner())
    assert r.row["objects_total"] == 2
    releases = [e for _, e in r.events if "released" in e]
    assert len(releases) == 2, r.events  # both cubes were picked and thrown
    if robot == "ur5e":  # the Franka's joint speed limits cannot reach the release speed (see README)
        assert r.row["success"], r.row["detail"]


@pytest.mark.e2e  # closed-loop episodes in the simulator
def test_latency_matching_matters_for_tossing(calibrations: dict[str, LatencyCalibration]) -> None:
    on = run_episode(RolloutConfig(task="dynamic_toss", robot="ur5e"), 1, [calibrations["ur5e"]], ScriptedRunner())
    off = run_episode(RolloutConfig(task="dynamic_toss", robot="ur5e", latency_matching=False), 1,
                      [calibrations["ur5e"]], ScriptedRunner())
    assert on.row["objects_success"] == 2, on.row["detail"]
    assert off.row["objects_success"] < 2, off.row["detail"]


@pytest.mark.e2e  # closed-loop episodes in the simulator
def test_moving_the_base_mid_episode_does_not_change_the_outcome(calibrations: dict[str, LatencyCalibration]
                                                                 ) -> None:
    cal = [calibrations["ur5e"]]
    move = (3.0, 0.04, -0.03)  # 3 s in, before the grasp: 4 cm along x, -3 cm along y
    # the same episode without the move succeeds: test_scripted_cup_arrangement_succeeds[ur5e]
    moved = run_episode(RolloutConfig(task="cup_arrangement", robot="ur5e", base_move=move), 0, cal, ScriptedRunner())
    assert moved.row["success"], moved.row["detail"]
    assert any("base moved" in e for _, e in moved.events)
    # the same move throws off a policy that keeps the table where it first saw it (absolute targets)
    fixed = run_episode(RolloutConfig(task="cup_arrangement", robot="ur5e", base_move=move, anchor="first"), 0, cal,
                        ScriptedRunner())
    assert not fixed.row["success"]


@pytest.mark.e2e  # closed-loop episodes in the simulator
@pytest.mark.parametrize("robot", ROBOT_NAMES)
def test_scripted_box_lift_on_two_arms(robot: str, calibrations: dict[str, LatencyCalibration]) -> None:
    """The two-gripper task of the virtual gripper on two arms: both grippers hold the box (soft-synced
    cameras, one controller), it is carried to its target and put down level."""
    r = run_episode(RolloutConfig(task="box_lift", robot=robot), 0, [calibrations[robot]] * 2, ScriptedRunner())
    assert r.row["success"], r.row["detail"]
    assert {e for _, e in r.events if "grasped" in e} == {"arm 0 grasped box", "arm 1 grasped box"}
    assert r.row["safety_events"] == 0


class _BrokenRunner(ScriptedRunner):
    name = "broken"

    def make(self, task, world, cfg):  # type: ignore[no-untyped-def]
        raise RuntimeError("no policy here")


@pytest.mark.e2e  # closed-loop episodes in the simulator
def test_an_episode_that_cannot_run_is_a_failed_row_and_the_rest_go_on(calibrations: dict[str, LatencyCalibration]
                                                                      ) -> None:
    from deploy.evaluation import run_evaluation

    res = run_evaluation(RolloutConfig(task="cup_arrangement", robot="ur5e"), 2, [calibrations["ur5e"]],
                         _BrokenRunner())
    assert [r.row["success"] for r in res] == [False, False]
    assert all(r.row["stop_reason"] == "error: RuntimeError: no policy here" for r in res)


@pytest.mark.e2e  # closed-loop episodes in the simulator
def test_rollout_video_shows_both_views(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import av

    from deploy.evaluation import _VideoWriter

    task = get_deploy_task("cup_arrangement")
    world = SimWorld(task.sim_task, task.grippables, [SimArmConfig(robot="ur5e")], [SimLatencies()],
                     wrist_size=(160, 120))
    try:
        world.arms[0].teleport(task.start_pose(0))
        world.reset(task.sample_objects(np.random.default_rng(0)))
        writer = _VideoWriter(tmp_path / "v.mp4", 10.0)
        for _ in range(4):
            writer.add(world)
            world.sleep(0.1)
        writer.close()
    finally:
        world.close()
    with av.open(str(tmp_path / "v.mp4")) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == 4 and frames[0].shape == (360, 960, 3)
    left, right = frames[0][:, :480], frames[0][:, 480:]
    assert left.std() > 20  # the third-person view
    assert right[:, :60].mean() < 10 and right[150:210, 200:280].mean() > 40  # the fisheye circle in black
    assert not list(tmp_path.glob(".*part*"))  # written to a temporary name and renamed


def test_each_task_is_one_definition() -> None:
    """A deploy task's plan and success check are its virtual task's, defined in the one module beside its objects
    and the demonstrator (issue M: the copies had drifted, the cup put down at +3 mm in one and +4 mm in the other)."""
    import inspect

    for name, task in DEPLOY_TASKS.items():
        sim = type(task.sim_task)
        where = {m: inspect.getmodule(getattr(sim, m)) for m in ("objects_xml", "plan_demo", "robot_plan", "check")}
        assert len(set(where.values())) == 1, f"{name}: {where}"
        assert sim.__module__ == f"umi_ops.sim.tasks.{name}"
