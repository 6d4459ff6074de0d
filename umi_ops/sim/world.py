"""The MuJoCo world of a virtual session and the rollout of one plan.

Grippers and fingers are mocap bodies posed from the demonstrator's trajectory; task
objects are free bodies under real physics (gravity, contacts with table and saucer).
A grasped object follows its gripper's TCP rigidly from the moment the fingers close
until they open (the attachment), then physics takes it again.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from umi_ops import se3
from umi_ops.config import TagConfig
from umi_ops.sim.gripper import GripperModel
from umi_ops.sim.motion import DenseTrajectory
from umi_ops.sim.scene import build_scene_xml, finger_body_name
from umi_ops.sim.tasks.base import Attachment, Task

FloatArray = NDArray[np.float64]
PARKED = se3.translation(0.0, 0.0, -3.0)  # below the floor, out of every view


_SCENES: dict[tuple[Any, ...], tuple[str, dict[str, bytes]]] = {}
_SCENES_KEPT = 2


def _scene(task: Task, n_grippers: int, tags: TagConfig, gripper: GripperModel, seed: int, face_size: int
           ) -> tuple[str, dict[str, bytes]]:
    """:func:`build_scene_xml` of these arguments, the last few kept: its procedural textures take seconds, and
    an evaluation builds the same room (same seed) for every episode. The scene is a pure function of them."""
    clear = bool(getattr(task, "clear_far_edge", False))
    key = (type(task).__qualname__, task.name, n_grippers, repr(tags), repr(gripper), seed, face_size, clear)
    hit = _SCENES.pop(key, None)
    if hit is None:
        hit = build_scene_xml(n_grippers=n_grippers, gripper_model=gripper, tags=tags, objects=task.objects_xml,
                              seed=seed, offscreen_size=face_size, clear_far_edge=clear)
    _SCENES[key] = hit  # most recent last
    while len(_SCENES) > _SCENES_KEPT:
        _SCENES.pop(next(iter(_SCENES)))
    return hit


class VirtualWorld:
    def __init__(
        self, task: Task, n_grippers: int, tags: TagConfig, gripper: GripperModel, seed: int, face_size: int,
        extend: Callable[[mujoco.MjSpec], None] | None = None,
    ) -> None:
        """``extend``, if given, edits the scene's :class:`mujoco.MjSpec` before it compiles (e.g. adds robot arms)."""
        xml, assets = _scene(task, n_grippers, tags, gripper, seed, face_size)
        self.xml = xml
        if extend is None:
            self.model = mujoco.MjModel.from_xml_string(xml, assets)
        else:
            spec = mujoco.MjSpec.from_string(xml, assets=assets)
            extend(spec)
            self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.task = task
        self.gripper = gripper
        self.n_grippers = n_grippers
        self._mocap = [int(self.model.body(f"gripper{i}").mocapid[0]) for i in range(n_grippers)]
        self._fingers = [
            [int(self.model.body(finger_body_name(i, s)).mocapid[0]) for s in (-1, 1)] for i in range(n_grippers)
        ]
        self._obj_qpos = {n: int(self.model.joint(n).qposadr[0]) for n in task.object_names}
        self._obj_qvel = {n: int(self.model.joint(n).dofadr[0]) for n in task.object_names}
        self._obj_body = {n: int(self.model.body(n).id) for n in task.object_names}

    @property
    def dt(self) -> float:
        return float(self.model.opt.timestep)

    def reset(self, objects: dict[str, FloatArray]) -> None:
        mujoco.mj_resetData(self.model, self.data)
        for name, T in objects.items():
            self.set_object(name, T)
        for i in range(self.n_grippers):
            self.set_gripper(i, PARKED, 0.0)
        mujoco.mj_forward(self.model, self.data)

    def set_gripper(self, i: int, T_world_cam: FloatArray, width: float) -> None:
        q = np.empty(4)  # MuJoCo's own conversion: called every physics tick of a deployment, scipy's is 10x slower
        mujoco.mju_mat2Quat(q, np.ascontiguousarray(T_world_cam[:3, :3], dtype=np.float64).reshape(9))
        self.data.mocap_pos[self._mocap[i]] = T_world_cam[:3, 3]
        self.data.mocap_quat[self._mocap[i]] = q
        for side, mid in zip((-1, 1), self._fingers[i], strict=True):
            p = T_world_cam[:3, :3] @ np.array([side * width / 2, 0.0, 0.0]) + T_world_cam[:3, 3]
            self.data.mocap_pos[mid] = p
            self.data.mocap_quat[mid] = q

    def set_object(self, name: str, T: FloatArray, zero_velocity: bool = True) -> None:
        a = self._obj_qpos[name]
        self.data.qpos[a : a + 3] = T[:3, 3]
        self.data.qpos[a + 3 : a + 7] = Rotation.from_matrix(T[:3, :3]).as_quat(scalar_first=True)
        if zero_velocity:
            v = self._obj_qvel[name]
            self.data.qvel[v : v + 6] = 0.0

    def set_object_velocity(self, name: str, v: FloatArray, omega: FloatArray) -> None:
        """Linear ``v`` (m/s) and angular ``omega`` (rad/s) velocity of a free object, both world frame."""
        a = self._obj_qvel[name]
        self.data.qvel[a : a + 3] = v
        self.data.qvel[a + 3 : a + 6] = self.object_pose(name)[:3, :3].T @ omega  # MuJoCo: body frame

    def object_pose(self, name: str) -> FloatArray:
        b = self._obj_body[name]
        return se3.make_T(self.data.xmat[b].reshape(3, 3).copy(), self.data.xpos[b].copy())


def trajectory_twist(traj: DenseTrajectory, t: float, T_world_obj: FloatArray, dt: float = 2e-3
                     ) -> tuple[FloatArray, FloatArray]:
    """World velocity ``(v, omega)`` of a point rigidly held at ``T_world_obj`` by ``traj``'s TCP at time ``t``."""
    Ta, Tb = traj.T_world_tcp(max(t - dt, 0.0)), traj.T_world_tcp(t)
    omega = Rotation.from_matrix(Tb[:3, :3] @ Ta[:3, :3].T).as_rotvec() / dt
    v_tcp = (Tb[:3, 3] - Ta[:3, 3]) / dt
    return v_tcp + np.cross(omega, T_world_obj[:3, 3] - Tb[:3, 3]), omega


@dataclass
class FrameState:
    """Ground truth at one rendered frame (true rollout time ``t``)."""

    t: float
    T_world_cam: list[FloatArray]  # per gripper
    width: list[float]
    objects: dict[str, FloatArray]
    # Poses the world's kinematic parts (grippers, held objects) at another time t (s), e.g. a
    # sub-frame inside the exposure for motion blur; call it with ``t`` again to restore the frame.
    repose: Callable[[float], None] = field(default=lambda t: None, repr=False)


def rollout(
    world: VirtualWorld,
    trajectories: list[DenseTrajectory],
    initial_objects: dict[str, FloatArray],
    attachments: list[Attachment],
    frame_times: FloatArray,
    T_cam_tcp: FloatArray,
) -> Iterator[FrameState]:
    """Step physics through the plan; at each of ``frame_times`` (true s) pose the world exactly and yield.

    After each yield the world's ``data`` holds that frame's state, ready to render.
    """
    world.reset(initial_objects)
    held: dict[str, tuple[Attachment, FloatArray]] = {}
    T_tcp_cam = se3.inv(T_cam_tcp)

    def pose_all(t: float, grasp_events: bool = True) -> None:
        for i, tr in enumerate(trajectories):
            world.set_gripper(i, tr.T_world_tcp(t) @ T_tcp_cam, float(tr.width_at(t)))
        if not grasp_events:  # a sub-frame inside the exposure: move what is held, change no grasp
            for a, T_tcp_obj in held.values():
                world.set_object(a.obj, trajectories[a.gripper].T_world_tcp(t) @ T_tcp_obj)
            return
        for a in attachments:
            if a.t_on <= t < a.t_off:
                if a.obj not in held:
                    T_tcp_obj = se3.inv(trajectories[a.gripper].T_world_tcp(t)) @ world.object_pose(a.obj)
                    held[a.obj] = (a, T_tcp_obj)
                world.set_object(a.obj, trajectories[a.gripper].T_world_tcp(t) @ held[a.obj][1])
            elif a.obj in held and t >= a.t_off:
                if a.release_velocity:
                    world.set_object_velocity(a.obj, *trajectory_twist(trajectories[a.gripper], t, world.object_pose(a.obj)))
                del held[a.obj]

    m, d = world.model, world.data

    def repose(t: float) -> None:
        pose_all(t, grasp_events=False)
        mujoco.mj_forward(m, d)

    for t_frame in frame_times:
        while d.time + world.dt <= t_frame:
            pose_all(float(d.time))
            mujoco.mj_step(m, d)
        pose_all(float(t_frame))
        mujoco.mj_forward(m, d)
        yield FrameState(
            t=float(t_frame),
            T_world_cam=[tr.T_world_tcp(t_frame) @ T_tcp_cam for tr in trajectories],
            width=[float(tr.width_at(t_frame)) for tr in trajectories],
            objects={n: world.object_pose(n) for n in world.task.object_names},
            repose=repose,
        )
