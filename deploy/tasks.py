"""Deployment tasks: the virtual task's objects on the robot's table, an initial-state distribution, a
scripted plan from the true scene state, and the automatic success check.

- ``cup_arrangement`` (UMI's rubric): the cup ends upright on the saucer with its handle within
  +-15 deg of the robot's left (world -x: the robot stands on the demonstrator's side of the table).
- ``dynamic_toss``: each cube tossed into its bin beyond the arm's reach; success counted per object,
  an episode succeeds when every object does.
- ``box_lift`` (two arms): the virtual gripper's two-handed task, the long box lifted by both ends,
  carried and put down where planned.

Plans are in the table-tag frame and start at the arm's pose (:func:`pose_plan`: minimum-jerk position,
shortest-arc rotation per segment). They are what :class:`deploy.scripted.ScriptedPolicy` follows.
N tasks + M methods: a task is one class in :data:`DEPLOY_TASKS`; nothing else branches on its name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from deploy.controller import SafetyConfig
from deploy.sim_world import Grippable, SimWorld
from umi_ops import se3
from umi_ops.kinematics.feasibility import RobotPlacement, default_placement
from umi_ops.sim.motion import DenseTrajectory, PoseKey, pose_plan
from umi_ops.sim.tasks import box_lift as box
from umi_ops.sim.tasks import cup_arrangement as cup
from umi_ops.sim.tasks import dynamic_toss as toss
from umi_ops.sim.tasks.base import Task

FloatArray = NDArray[np.float64]


def key(p: FloatArray, yaw: float, pitch: float, width: float, duration: float = 1.0, hold: float = 0.0,
        roll: float = 0.0) -> PoseKey:
    """A :class:`PoseKey` from a position and the virtual gripper's yaw/pitch/roll convention."""
    return PoseKey.at(p, yaw, pitch, width, duration, hold, roll)


def yaw_of(T: FloatArray) -> float:
    """Heading (rad) of an object's x axis in the table plane."""
    return math.atan2(T[1, 0], T[0, 0])


@dataclass(frozen=True)
class TaskOutcome:
    success: bool
    objects_total: int
    objects_success: int
    detail: str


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


HANDLE_TOL = math.radians(15.0)
UPRIGHT_TOL = math.radians(12.0)


@dataclass(frozen=True)
class CupArrangementTask:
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

    def plan(self, start: list[FloatArray], width: list[float], objects: dict[str, FloatArray]) -> list[DenseTrajectory]:
        T0 = start[0]
        c, s = objects["cup"], objects["saucer"]
        cup_xy, saucer_xy = c[:2, 3], s[:2, 3]
        delta = cup.handle_turn(c)
        _, a_g, a_p = cup.headings(T0[:2, 3], c, delta)  # share the turn between grasp and place
        pitch = 1.0
        look_g = np.array([-math.sin(a_g), math.cos(a_g), 0.0])
        look_p = np.array([-math.sin(a_p), math.cos(a_p), 0.0])
        top = np.array([*cup_xy, cup.GRASP_Z])
        pre = top - 0.05 * look_g + np.array([0.0, 0.0, 0.07])
        lift = top + np.array([0.0, 0.0, 0.1])
        over = np.array([*saucer_xy, cup.PLACE_Z + 0.08])
        place = np.array([*saucer_xy, cup.PLACE_Z])
        retreat = place - 0.08 * look_p + np.array([0.0, 0.0, 0.12])
        w_open, w_grip = cup.W_OPEN, cup.W_GRIP
        mid = 0.5 * (lift + over)
        keys = [
            PoseKey(T0, width[0], hold=0.1),
            key(pre, a_g, pitch, w_open, duration=_travel(T0[:3, 3], pre), hold=0.1),
            key(top, a_g, pitch, w_open, duration=0.9, hold=0.1),
            key(top, a_g, pitch, w_grip, duration=0.5, hold=0.2),
            key(lift, a_g, pitch - 0.1, w_grip, duration=0.8),
            key(mid, a_g + 0.5 * delta, pitch - 0.1, w_grip, duration=0.5 * _travel(lift, over) + 0.3 * abs(delta)),
            key(over, a_p, pitch - 0.1, w_grip, duration=0.5 * _travel(lift, over) + 0.3 * abs(delta), hold=0.1),
            key(place, a_p, pitch, w_grip, duration=0.8, hold=0.2),
            key(place, a_p, pitch, w_open, duration=0.5, hold=0.1),
            key(retreat, a_p, 0.7, w_open, duration=0.9, hold=0.3),
        ]
        return [pose_plan(keys)]

    def evaluate(self, world: SimWorld) -> TaskOutcome:
        objects, held = world.object_poses(), world.held()
        c, s = objects["cup"], objects["saucer"]
        tilt = math.acos(float(np.clip(c[2, 2], -1.0, 1.0)))
        off = float(np.linalg.norm(c[:2, 3] - s[:2, 3]))
        on_saucer = off < cup.SAUCER_RADIUS - cup.CUP_RADIUS + 0.012 and c[2, 3] > s[2, 3] + 0.005 \
            and c[2, 3] < s[2, 3] + 0.03
        handle = cup.wrap(yaw_of(c) - cup.HANDLE_GOAL_YAW)
        checks = {"released": "cup" not in held, "upright": tilt < UPRIGHT_TOL, "on the saucer": on_saucer,
                  "handle left": abs(handle) < HANDLE_TOL}
        ok = all(checks.values())
        detail = (f"tilt {math.degrees(tilt):.1f} deg, {off * 1000:.0f} mm from the saucer centre, handle "
                  f"{math.degrees(handle):+.1f} deg from the left")
        failed = [k for k, v in checks.items() if not v]
        return TaskOutcome(ok, 1, int(ok), detail if ok else f"not {', not '.join(failed)}: {detail}")


@dataclass(frozen=True)
class DynamicTossTask:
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
        keys, releases = toss.toss_keys(start[0], width[0], [objects[n] for n in toss.OBJECTS], self.params)
        return [toss.toss_motion(keys, releases)]

    def evaluate(self, world: SimWorld) -> TaskOutcome:
        objects = world.object_poses()
        inside = toss.objects_in_bins(objects)
        n = sum(inside)
        where = ", ".join(f"{name} {'in' if ok else 'not in'} its bin at {np.round(objects[name][:3, 3], 2).tolist()}"
                          for name, ok in zip(toss.OBJECTS, inside, strict=True))
        return TaskOutcome(n == len(inside), len(inside), n, where)


@dataclass(frozen=True)
class BoxLiftTask:
    """The two-handed task of the virtual gripper (:mod:`umi_ops.sim.tasks.box_lift`) on two arms: grasp the
    long box by its ends, lift it, carry it ``carry`` (m, table frame) and put it down; success when it rests
    there within ``tol`` m, level within 5 deg, and both grippers have let go."""

    name: str = "box_lift"
    sim_task: Task = field(default_factory=box.BoxLift)
    n_arms: int = 2
    speed: float = 0.5
    max_duration_s: float = 14.0
    grippables: tuple[Grippable, ...] = (
        Grippable("box", 2 * box.BOX_HALF[1], (-box.BOX_HALF[0], 0.0, 0.0), (box.BOX_HALF[0], 0.0, 0.0)),)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    carry: tuple[float, float] = (0.06, -0.04)
    lift: float = 0.12
    tol: float = 0.02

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

    def target(self, box0: FloatArray) -> FloatArray:
        T = box0.copy()
        T[:2, 3] += np.array(self.carry)
        return T

    def plan(self, start: list[FloatArray], width: list[float], objects: dict[str, FloatArray]) -> list[DenseTrajectory]:
        b0 = objects["box"]
        b1 = self.target(b0)
        yaw_b = yaw_of(b0)
        w_open, w_grip = 0.078, 2 * box.BOX_HALF[1] - 0.003
        pitch = 0.7
        t_pre = max(_travel(start[i][:3, 3], self._grasp(b0, i)) for i in range(2))
        plans = []
        for i in range(2):
            side = -1 if i == 0 else 1
            heading = yaw_b + side * math.pi / 2  # look along the box towards its centre
            out = np.array([side * math.cos(yaw_b), side * math.sin(yaw_b), 0.0])
            g0, g1 = self._grasp(b0, i), self._grasp(b1, i)
            up = 0.5 * (g0 + g1) + np.array([0.0, 0.0, self.lift])
            keys = [PoseKey(start[i], width[i], hold=0.1),
                    key(g0 + 0.05 * out + np.array([0.0, 0.0, 0.05]), heading, pitch, w_open, duration=t_pre, hold=0.1),
                    key(g0, heading, pitch, w_open, duration=0.8, hold=0.1),
                    key(g0, heading, pitch, w_grip, duration=0.5, hold=0.2),
                    key(up, heading, pitch, w_grip, duration=1.2),
                    key(g1, heading, pitch, w_grip, duration=1.2, hold=0.2),
                    key(g1, heading, pitch, w_open, duration=0.5, hold=0.1),
                    key(g1 + 0.1 * out + np.array([0.0, 0.0, 0.1]), heading, 0.55, w_open, duration=0.9, hold=0.3)]
            plans.append(pose_plan(keys))
        return plans

    @staticmethod
    def _grasp(T_box: FloatArray, arm: int) -> FloatArray:
        side = -1 if arm == 0 else 1
        local = np.array([side * (box.BOX_HALF[0] - box.GRASP_INSET), 0.0, 0.012])
        return se3.transform_points(T_box, local[None])[0]

    def evaluate(self, world: SimWorld) -> TaskOutcome:
        b, goal = world.object_poses()["box"], self.target(world.initial_objects["box"])
        held = world.held()
        off = float(np.linalg.norm(b[:2, 3] - goal[:2, 3]))
        tilt = math.acos(float(np.clip(b[2, 2], -1.0, 1.0)))
        checks = {"held by both grippers": world.gripped.get("box", set()) == {0, 1}, "released": "box" not in held,
                  "at the target": off < self.tol,
                  "level": tilt < math.radians(5.0), "on the table": abs(b[2, 3] - box.BOX_HALF[2]) < 0.01}
        ok = all(checks.values())
        detail = f"{off * 1000:.0f} mm from the target, tilt {math.degrees(tilt):.1f} deg"
        failed = [k for k, v in checks.items() if not v]
        return TaskOutcome(ok, 1, int(ok), detail if ok else f"not {', not '.join(failed)}: {detail}")


def _travel(a: FloatArray, b: FloatArray, speed: float = 0.25) -> float:
    return max(0.6, float(np.linalg.norm(np.asarray(b) - np.asarray(a))) / speed)


DEPLOY_TASKS: dict[str, DeployTask] = {t.name: t for t in (CupArrangementTask(), DynamicTossTask(), BoxLiftTask())}


def get_deploy_task(name: str) -> DeployTask:
    try:
        return DEPLOY_TASKS[name]
    except KeyError:
        raise ValueError(f"unknown deploy task {name!r}; known: {', '.join(sorted(DEPLOY_TASKS))}") from None
