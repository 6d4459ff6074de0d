"""Every virtual scene compiles, steps without MuJoCo warnings, and its objects rest stably."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from umi_ops.config import UmiHardware
from umi_ops.sim.gripper import GripperModel
from umi_ops.sim.tasks import TASKS
from umi_ops.sim.world import VirtualWorld

CASES = [(name, n) for name, task in TASKS.items() for n in task.gripper_counts]


@pytest.mark.parametrize("task_name,n_grippers", CASES)
def test_scene_compiles_and_rests(task_name: str, n_grippers: int) -> None:
    hw = UmiHardware()
    task = TASKS[task_name]
    world = VirtualWorld(task, n_grippers, hw.tags, GripperModel(), seed=1, face_size=64)
    rest = task.rest_poses()
    world.reset(rest)
    for _ in range(500):  # 1 s
        mujoco.mj_step(world.model, world.data)
    assert all(w.number == 0 for w in world.data.warning), [w.number for w in world.data.warning]
    for name, T in rest.items():
        moved = np.linalg.norm(world.object_pose(name)[:3, 3] - T[:3, 3])
        assert moved < 2e-3, f"{name} moved {moved * 1000:.1f} mm at rest"


def test_cup_demos_put_the_cup_on_the_saucer_handle_left() -> None:
    """Physics rollout of a planned demo (no rendering): the cup ends upright on the saucer, handle to -x."""
    from scipy.spatial.transform import Rotation

    from umi_ops.sim.world import rollout

    hw = UmiHardware()
    task = TASKS["cup_arrangement"]
    world = VirtualWorld(task, 1, hw.tags, GripperModel(), seed=1, face_size=64)
    directions = set()
    for idx in range(4):
        plan = task.plan_demo(np.random.default_rng([5, idx]), idx, 1, hw.gripper.T_cam_tcp)
        times = np.arange(0, plan.duration - 0.05, 1 / 30)
        last = None
        for last in rollout(world, plan.trajectories, plan.initial_objects, plan.attachments, times,
                            hw.gripper.T_cam_tcp):
            pass
        assert last is not None
        cup, saucer = last.objects["cup"], last.objects["saucer"]
        assert np.linalg.norm(cup[:2, 3] - saucer[:2, 3]) < 0.02
        assert abs(cup[2, 3] - 0.01) < 0.005  # resting on the saucer plate
        assert cup[2, 2] > 0.99  # upright
        handle = cup[:3, 0]  # handle along the cup's +x
        assert handle[0] < -0.9, f"handle direction {handle}"
        moved = np.linalg.norm(cup[:2, 3] - plan.initial_objects["cup"][:2, 3])
        assert moved > 0.2
        directions.add(plan.info["turn_direction"])
        if plan.info["handle_started_away"]:
            assert abs(plan.info["turn"]) > 2.5
        assert Rotation.from_matrix(cup[:3, :3]).magnitude() >= 0
    assert directions == {"cw", "ccw"}
