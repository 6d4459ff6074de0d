"""Deployment tasks: the virtual task's objects on the robot's table, an initial-state distribution, a
scripted plan from the true scene state, and the automatic success check.

- ``cup_arrangement`` (UMI's rubric): the cup ends upright on the saucer with its handle within
  +-15 deg of the robot's left (world -x: the robot stands on the demonstrator's side of the table).
- ``dynamic_toss``: each cube tossed into its bin beyond the arm's reach; success counted per object,
  an episode succeeds when every object does.
- ``box_lift`` (two arms): the virtual gripper's two-handed task, the long box lifted by both ends,
  carried and put down where planned.

Each task is one definition: its objects, the demonstrator's plan, the scripted robot's plan and the success check
live in its module under :mod:`umi_ops.sim.tasks` (``robot_plan``, ``check``); a deploy task adds only the work
cell (arm placement, start pose and width, safety limits, what the simulated fingers can grip). Plans are in the
table-tag frame and start at the arm's pose; they are what :class:`deploy.scripted.ScriptedPolicy` follows.
N tasks + M methods: a task is one class in :data:`DEPLOY_TASKS`; nothing else branches on its name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, cast

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from deploy.controller import SafetyConfig
from deploy.sim_world import Grippable, SimWorld
from umi_ops import se3
from umi_ops.kinematics.feasibility import RobotPlacement, default_placement
from umi_ops.sim.motion import DenseTrajectory
from umi_ops.sim.tasks import box_lift as box
from umi_ops.sim.tasks import cup_arrangement as cup
from umi_ops.sim.tasks import dynamic_toss as toss
from umi_ops.sim.tasks.base import EpisodeEnd, Task, TaskOutcome
from umi_ops.sim.tasks.common import key

FloatArray = NDArray[np.float64]


__all__ = ["DEPLOY_TASKS", "BoxLiftTask", "CupArrangementTask", "DeployTask", "DynamicTossTask", "TaskOutcome",
           "episode_end", "get_deploy_task"]


def episode_end(world: SimWorld) -> EpisodeEnd:
    """What a task's success check sees of the world at an episode's end."""
    return EpisodeEnd(world.object_poses(), world.held(), world.gripped, world.initial_objects)


class DeployTask(Protocol):
    @property
    def name(self) -> str: ...
    @property
    def sim_task(self) -> Task: ...
    @property
    def n_arms(self) -> int: ...
    @property
    def speed(self) -> float:
        """The default execution speed factor."""
        ...
    @property
    def max_duration_s(self) -> float:
        """Task time (at speed 1) an episode may take."""
        ...
    @property
    def grippables(self) -> tuple[Grippable, ...]: ...
    @property
    def safety(self) -> SafetyConfig: ...

    def placement(self, robot: str, arm: int) -> RobotPlacement: ...

    def start_pose(self, arm: int) -> FloatArray:
        """World TCP pose each episode starts from (the arm is moved there by IK before the clock starts)."""
        ...

    def start_width(self, arm: int) -> float:
        """Finger width (m) each episode starts with: where the demonstrations start, so that the first
        wrist image shows the fingers as the demos' first frames do."""
        ...

    def sample_objects(self, rng: np.random.Generator) -> dict[str, FloatArray]: ...

    def plan(self, start: list[FloatArray], width: list[float], objects: dict[str, FloatArray]) -> list[DenseTrajectory]:
        """Per arm, a dense plan (table frame) from its start pose and width, given the objects' table-frame poses."""
        ...

    def evaluate(self, world: SimWorld) -> TaskOutcome:
        """Success from the world at the episode's end (objects' poses, what is held, the initial state)."""
        ...


class _OneDefinition:
    """A deploy task's plan and success check: its virtual task's (``robot_plan``, ``check``)."""

    sim_task: Task

    def plan(self, start: list[FloatArray], width: list[float], objects: dict[str, FloatArray]) -> list[DenseTrajectory]:
        return self.sim_task.robot_plan(start, width, objects)

    def evaluate(self, world: SimWorld) -> TaskOutcome:
        return self.sim_task.check(episode_end(world))


@dataclass(frozen=True)
class CupArrangementTask(_OneDefinition):
    name: str = "cup_arrangement"
    sim_task: Task = field(default_factory=cup.CupArrangement)
    n_arms: int = 1
    speed: float = 0.5
    max_duration_s: float = 16.0
    grippables: tuple[Grippable, ...] = (
        Grippable("cup", 2 * cup.CUP_RADIUS, (0.0, 0.0, 0.012), (0.0, 0.0, 2 * cup.CUP_HALF_HEIGHT - 0.008)),)
    safety: SafetyConfig = field(default_factory=SafetyConfig)

    def placement(self, robot: str, arm: int) -> RobotPlacement:
        return RobotPlacement()

    def start_pose(self, arm: int) -> FloatArray:
        (x, y, z), yaw, pitch, width = cup.START
        return key(np.array([x, y, z]), yaw, pitch, width).T

    def start_width(self, arm: int) -> float:
        return float(cup.START[3])

    def sample_objects(self, rng: np.random.Generator) -> dict[str, FloatArray]:
        return cup.sample_objects(rng)  # the demonstrations' own distribution



@dataclass(frozen=True)
class DynamicTossTask(_OneDefinition):
    name: str = "dynamic_toss"
    sim_task: Task = field(default_factory=toss.DynamicToss)
    n_arms: int = 1
    speed: float = 1.0
    max_duration_s: float = 15.0
    grippables: tuple[Grippable, ...] = tuple(
        Grippable(n, 2 * toss.CUBE_HALF, (0.0, 0.0, -0.5 * toss.CUBE_HALF), (0.0, 0.0, 0.8 * toss.CUBE_HALF))
        for n in toss.OBJECTS)
    safety: SafetyConfig = field(default_factory=lambda: SafetyConfig(max_tcp_speed=2.5, max_rot_speed=4.0))
    params: toss.TossParams = field(default_factory=toss.TossParams)

    def placement(self, robot: str, arm: int) -> RobotPlacement:
        return RobotPlacement(x=0.0, y=-0.55, z=0.0, yaw=math.pi / 2)

    def start_pose(self, arm: int) -> FloatArray:
        return key(np.array([0.0, -0.1, 0.35]), 0.0, 0.8, self.start_width(arm)).T

    def start_width(self, arm: int) -> float:
        return 0.07

    def sample_objects(self, rng: np.random.Generator) -> dict[str, FloatArray]:
        return self.sim_task.sample_objects(rng)  # type: ignore[attr-defined, no-any-return]

    def plan(self, start: list[FloatArray], width: list[float], objects: dict[str, FloatArray]) -> list[DenseTrajectory]:
        return cast(toss.DynamicToss, self.sim_task).robot_plan(start, width, objects, self.params)


@dataclass(frozen=True)
class BoxLiftTask(_OneDefinition):
    """The two-handed task of the virtual gripper (:mod:`umi_ops.sim.tasks.box_lift`) on two arms: grasp the
    long box by its ends, lift it, carry it :data:`~umi_ops.sim.tasks.box_lift.CARRY` (m, table frame) and put it
    down (plan and success check: :class:`~umi_ops.sim.tasks.box_lift.BoxLift`)."""

    name: str = "box_lift"
    sim_task: Task = field(default_factory=box.BoxLift)
    n_arms: int = 2
    speed: float = 0.5
    max_duration_s: float = 14.0
    grippables: tuple[Grippable, ...] = (
        Grippable("box", 2 * box.BOX_HALF[1], (-box.BOX_HALF[0], 0.0, 0.0), (box.BOX_HALF[0], 0.0, 0.0)),)
    safety: SafetyConfig = field(default_factory=SafetyConfig)

    def placement(self, robot: str, arm: int) -> RobotPlacement:
        return default_placement(robot, arm, 2)

    def start_pose(self, arm: int) -> FloatArray:
        side = -1 if arm == 0 else 1
        return key(np.array([side * 0.3, 0.0, 0.22]), side * math.pi / 2, 0.6, self.start_width(arm)).T

    def start_width(self, arm: int) -> float:
        return 0.07

    def sample_objects(self, rng: np.random.Generator) -> dict[str, FloatArray]:
        p = np.array([rng.uniform(-0.04, 0.04), rng.uniform(0.08, 0.16), box.BOX_HALF[2]])
        return {"box": se3.make_T(Rotation.from_euler("z", rng.uniform(-0.15, 0.15)), p)}



DEPLOY_TASKS: dict[str, DeployTask] = {t.name: t for t in (CupArrangementTask(), DynamicTossTask(), BoxLiftTask())}


def get_deploy_task(name: str) -> DeployTask:
    try:
        return DEPLOY_TASKS[name]
    except KeyError:
        raise ValueError(f"unknown deploy task {name!r}; known: {', '.join(sorted(DEPLOY_TASKS))}") from None
