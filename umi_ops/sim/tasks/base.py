"""What a virtual task provides: its objects (MJCF), a demonstrator that plans demos, the scripted robot's plan
and the success check of a robot episode (deploy.tasks adds only the work cell: arm placement, safety limits).

N tasks + M methods = N + M code: a task is one module registered in
:data:`umi_ops.sim.tasks.TASKS`; nothing else branches on task names.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from umi_ops.sim.motion import DenseTrajectory
from umi_ops.sim.scene import SceneAssets

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Attachment:
    """While ``t_on <= t < t_off`` the object moves rigidly with gripper ``gripper``'s TCP
    (the grasp: a constraint that engages only while the fingers hold it). With ``release_velocity``
    the object leaves the fingers with the gripper's velocity at ``t_off`` (a toss); otherwise at rest."""

    obj: str
    gripper: int
    t_on: float
    t_off: float
    release_velocity: bool = False


@dataclass
class DemoPlan:
    trajectories: list[DenseTrajectory]  # one per gripper (TCP motion)
    initial_objects: dict[str, FloatArray]  # body name -> T_world_obj at t = 0
    attachments: list[Attachment] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)  # task-specific ground truth (e.g. turn direction)

    @property
    def duration(self) -> float:
        return min(tr.duration for tr in self.trajectories)


@dataclass(frozen=True)
class TaskOutcome:
    """A task's success check at an episode's end; ``detail`` says what the check saw (and what failed)."""

    success: bool
    objects_total: int
    objects_success: int
    detail: str


@dataclass(frozen=True)
class EpisodeEnd:
    """What a success check sees when a robot episode ends (table frame): the objects' poses, which gripper holds
    which object now, every gripper that closed on each object during the episode, the initial poses."""

    objects: Mapping[str, FloatArray]
    held: Mapping[str, int]
    gripped: Mapping[str, set[int]]
    initial: Mapping[str, FloatArray]


def outcome(checks: Mapping[str, bool], detail: str) -> TaskOutcome:
    """One object's outcome from named checks: success when all pass, else the failed ones named."""
    ok = all(checks.values())
    failed = [k for k, v in checks.items() if not v]
    return TaskOutcome(ok, 1, int(ok), detail if ok else f"not {', not '.join(failed)}: {detail}")


class Task(Protocol):
    name: str
    description: str  # the instruction, as a person would give it (stored with training datasets)
    gripper_counts: tuple[int, ...]  # supported numbers of grippers
    object_names: tuple[str, ...]

    def objects_xml(self, assets: SceneAssets, rng: np.random.Generator) -> str: ...

    def rest_poses(self) -> dict[str, FloatArray]:
        """Object poses for mapping and calibration videos (the scene as left on the table)."""
        ...

    def plan_demo(self, rng: np.random.Generator, demo_index: int, n_grippers: int, T_cam_tcp: FloatArray) -> DemoPlan:
        ...

    def robot_plan(self, start: list[FloatArray], width: list[float],
                   objects: dict[str, FloatArray]) -> list[DenseTrajectory]:
        """Per arm, the scripted robot's dense plan (table frame) from its start pose and finger width, given the
        objects' table-frame poses (what ``deploy.scripted.ScriptedPolicy`` follows)."""
        ...

    def check(self, end: EpisodeEnd) -> TaskOutcome:
        """Success of a robot episode from the world at its end."""
        ...
