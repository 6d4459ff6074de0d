"""The hand-held demonstrator can record dynamic_toss: its planned tosses land every cube in its bin."""

from __future__ import annotations

import numpy as np
import pytest

from umi_ops.config import UmiHardware
from umi_ops.sim.gripper import GripperModel
from umi_ops.sim.tasks import get_task
from umi_ops.sim.tasks.dynamic_toss import OBJECTS, objects_in_bins, release_speed
from umi_ops.sim.world import VirtualWorld, rollout


def test_release_speed_is_ballistic() -> None:
    v = release_speed(np.array([0.0, 0.0, 0.5]), np.array([0.0, 0.45, -0.43]), np.radians(15.0))
    vx, vz = v * np.cos(np.radians(15.0)), v * np.sin(np.radians(15.0))
    t = 0.45 / vx
    assert 0.5 + vz * t - 0.5 * 9.81 * t * t == pytest.approx(-0.43, abs=1e-9)


def test_virtual_demonstrator_tosses_land_in_the_bins() -> None:
    task = get_task("dynamic_toss")
    hw = UmiHardware()
    world = VirtualWorld(task, 1, hw.tags, GripperModel(geometry=hw.gripper), 0, 32)
    landed = []
    for d in range(3):
        plan = task.plan_demo(np.random.default_rng(d), d, 1, hw.gripper.T_cam_tcp)
        assert [a.release_velocity for a in plan.attachments] == [True, True]
        before = {n: plan.initial_objects[n][:3, 3].copy() for n in OBJECTS}
        for st in rollout(world, plan.trajectories, plan.initial_objects, plan.attachments,
                          np.arange(0, plan.duration, 0.1), hw.gripper.T_cam_tcp):
            pass
        landed += objects_in_bins(st.objects)
        assert all(np.linalg.norm(st.objects[n][:3, 3] - before[n]) > 0.4 for n in OBJECTS)  # they flew
    assert all(landed), landed
