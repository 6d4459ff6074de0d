"""A scripted policy: the same relative action chunks a learned policy emits, computed from the true scene
state, to test the controller independently of learning.

Perception is what a perfect detector on the wrist camera would give (:attr:`deploy.arm.CameraFrame.scene`,
object poses in the camera frame at the frame's capture), combined with the observation's TCP pose at
that capture time: exactly the pairing latency matching is there to get right. At the first call the
policy reads the objects' poses in the table-tag frame and asks the task for a plan (table frame); each
call it re-perceives the table tag and returns the plan's next ``horizon`` steps, from the plan time the
observation says it is, as TCP poses relative to the current TCP pose (UMI's relative trajectory).

``anchor="first"`` (the ablation that mimics an absolute-action policy) keeps the table where it was
seen first instead: a robot base that moves during the episode then throws the plan off.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from deploy.controller import ActionChunk, Observation
from deploy.sim_world import TABLE
from deploy.tasks import DeployTask
from umi_ops import se3
from umi_ops.policy.representation import actions_from_poses
from umi_ops.sim.motion import DenseTrajectory

FloatArray = np.ndarray


class ScriptedPolicy:
    """Follows ``task``'s plan at ``speed`` (plan seconds per controller second); a chunk has ``horizon`` steps,
    step ``k`` ``policy_dt`` plan seconds after step ``k - 1`` (the controller spaces them ``policy_dt / speed``
    apart); :class:`deploy.evaluation.ScriptedRunner` gives its own ``policy_dt`` and ``action_horizon``."""

    def __init__(self, task: DeployTask, T_cam_tcp: FloatArray, policy_dt: float, horizon: int,
                 speed: float = 1.0, anchor: Literal["each", "first"] = "each") -> None:
        if anchor not in ("each", "first"):
            raise ValueError(f"anchor must be 'each' or 'first', got {anchor!r}")
        self.task = task
        self.T_tcp_cam = se3.inv(np.asarray(T_cam_tcp, dtype=np.float64))
        self.policy_dt, self.horizon, self.speed, self.anchor = policy_dt, horizon, speed, anchor
        self.reset()

    def reset(self) -> None:
        self.plans: list[DenseTrajectory] | None = None
        self._t0 = 0.0
        self._T_first: list[FloatArray] = []

    @property
    def duration_s(self) -> float:
        """Controller seconds the plan takes (after the first call), or the task's limit before it."""
        if self.plans is None:
            return self.task.max_duration_s / self.speed
        return max(p.duration for p in self.plans) / self.speed

    def _tables(self, obs: Observation) -> list[FloatArray]:
        out = []
        for i, r in enumerate(obs.robots):
            scene = r.frames[-1].scene
            if scene is None or TABLE not in scene:
                raise ValueError(f"scripted policy: camera {i}'s frame carries no perception (a simulated camera "
                                 "gives it; a real one does not)")
            out.append(r.T_world_tcp[-1] @ self.T_tcp_cam @ scene[TABLE])
        return out

    def __call__(self, obs: Observation) -> ActionChunk:
        tables = self._tables(obs)
        if self.plans is None:
            scene = obs.robots[0].frames[-1].scene
            assert scene is not None
            T_table_cam = se3.inv(scene[TABLE])
            objects = {n: T_table_cam @ T for n, T in scene.items() if n != TABLE}
            start = [se3.inv(tables[i]) @ r.T_world_tcp[-1] for i, r in enumerate(obs.robots)]
            widths = [float(r.gripper_width[-1]) for r in obs.robots]
            self.plans = self.task.plan(start, widths, objects)
            self._t0 = obs.t
            self._T_first = tables
        anchors = tables if self.anchor == "each" else self._T_first
        tau = np.asarray((obs.t - self._t0) * self.speed + self.policy_dt * np.arange(self.horizon), dtype=np.float64)
        T = np.stack([anchors[i] @ p.T_world_tcp(tau) for i, p in enumerate(self.plans)])  # (n, Ta, 4, 4)
        w = np.stack([p.width_at(tau) for p in self.plans])  # (n, Ta)
        action = actions_from_poses(T, w, obs.T_world_current, "relative")
        return ActionChunk.from_policy_action(action, obs, "relative")
