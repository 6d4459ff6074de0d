"""A simulated work cell: task objects under MuJoCo physics, one or two :class:`deploy.sim_arm.SimArm` arms,
and each arm's wrist fisheye camera, built from the same scene as the hand-held virtual gripper.

The scene is :class:`umi_ops.sim.world.VirtualWorld`'s (room, table, table tag, task objects, and per arm
the hand-held gripper's housing, soft fingers, finger tags and fisheye camera rig), with each robot arm
attached at its base placement. Each arm moves kinematically (:class:`SimArm`: IK and joint limits in
its own model); the world poses that arm's gripper and links from it every tick, then steps physics
for the objects. So robot observations look like the demonstrations, rendered by the same renderer.

Grasping: an object is held rigidly from the tick the fingers have closed to its grip width around
its grip segment (a :class:`Grippable`) until they open past it; it then leaves with the fingers'
velocity (a toss) or drops. Arms do not collide with objects (they are drawn only); a stated limit.

Base moves (:meth:`SimWorld.move_base`) shift an arm's true base while the arm keeps reporting poses in
the frame it was calibrated in, as a real arm bumped on its table would.
Time: every arm's clock ticks together; ``sleep`` on any arm (or on the world) steps the whole world.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from deploy.sim_arm import SimArm, SimArmConfig, SimLatencies
from umi_ops import se3
from umi_ops.config import UmiHardware
from umi_ops.kinematics.robots import build_arm_spec
from umi_ops.sim.gripper import GripperModel
from umi_ops.sim.tasks.base import Task
from umi_ops.sim.world import VirtualWorld

FloatArray = NDArray[np.float64]
TABLE = "table"  # the name of the table tag frame in a frame's perception


@dataclass(frozen=True)
class Grippable:
    """An object the fingers can hold: closed to at most ``grip_width + close_tol`` with the TCP within
    ``reach_tol`` of the segment ``p0``-``p1`` (object frame, m); released once opened past
    ``grip_width + open_tol``."""

    name: str
    grip_width: float
    p0: tuple[float, float, float]
    p1: tuple[float, float, float]
    reach_tol: float = 0.015
    close_tol: float = 0.003
    open_tol: float = 0.006


def _segment_distance(p: FloatArray, a: FloatArray, b: FloatArray) -> float:
    ab = b - a
    s = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + s * ab)))


def look_at_xyaxes(pos: FloatArray, target: FloatArray) -> list[float]:
    """MuJoCo camera ``xyaxes`` (x right, y up) for a camera at ``pos`` looking at ``target``, world z up."""
    R = se3.look_at(pos, target)[:3, :3]  # OpenCV: x right, y down, z forward
    return [*R[:, 0].tolist(), *(-R[:, 1]).tolist()]


OVERVIEW_CAMERA = "overview"


class SimWorld:
    """Task objects, arms and wrist cameras in one MuJoCo model, stepped together at the arms' control rate.

    ``arms[i]`` is arm ``i`` (:class:`SimArm`, implementing :class:`deploy.arm.Arm` and :class:`deploy.arm.Camera`);
    ``wrist_size`` = (width, height) renders wrist frames on demand at that size (None: no images, only
    perception). ``face_size`` is the cube-face resolution behind the fisheye.
    """

    def __init__(self, task: Task, grippables: Sequence[Grippable], arm_configs: Sequence[SimArmConfig],
                 latencies: Sequence[SimLatencies], seed: int = 0, wrist_size: tuple[int, int] | None = None,
                 overview_size: tuple[int, int] = (480, 360)) -> None:
        if not 1 <= len(arm_configs) <= 2 or len(latencies) != len(arm_configs):
            raise ValueError(f"give one or two arm configs with one SimLatencies each, got {len(arm_configs)} and "
                             f"{len(latencies)}")
        hz = {c.control_hz for c in arm_configs}
        if len(hz) != 1:
            raise ValueError(f"arms in one world must share a control rate, got {sorted(hz)} Hz")
        self.task = task
        self.grippables = {g.name: g for g in grippables}
        self.arms = [SimArm(c, lat) for c, lat in zip(arm_configs, latencies, strict=True)]
        for a in self.arms:
            a.connect()
        hw = UmiHardware()
        self.hardware = hw
        self.gripper_model = GripperModel(geometry=hw.gripper, mirrors_enabled=True)
        self.T_cam_tcp = hw.gripper.T_cam_tcp
        self.T_tcp_cam = se3.inv(self.T_cam_tcp)
        self._wrist_cfg = None
        face = 96
        if wrist_size is not None:
            from umi_ops.sim.session import SynthConfig

            self._wrist_cfg = SynthConfig(width=wrist_size[0], height=wrist_size[1])
            face = self._wrist_cfg.face_size
        self.overview_size = overview_size
        self._roots: list[list[str]] = []

        def add_arms(spec: mujoco.MjSpec) -> None:
            spec.visual.global_.offwidth = max(face, overview_size[0])
            spec.visual.global_.offheight = max(face, overview_size[1])
            for i, arm in enumerate(self.arms):
                a = build_arm_spec(arm.robot, visuals=True, with_gripper=False)
                for g in a.geoms:
                    g.contype, g.conaffinity = 0, 0
                a.option.integrator = spec.option.integrator  # the scene's options stay (no attach conflict)
                a.option.timestep = spec.option.timestep
                roots = [b.name for b in a.worldbody.bodies]
                T = arm.T_world_base
                frame = spec.worldbody.add_frame(pos=T[:3, 3].tolist(),
                                                 quat=Rotation.from_matrix(T[:3, :3]).as_quat(scalar_first=True).tolist())
                with warnings.catch_warnings():  # the arm's meshes are files of its package, not in-memory assets
                    warnings.filterwarnings("ignore", message="Attaching a child without asset dict")
                    spec.attach(a, frame=frame, prefix=f"arm{i}/")
                self._roots.append([f"arm{i}/{r}" for r in roots])
            pos = np.array([1.35, -0.55, 0.75])
            spec.worldbody.add_camera(name=OVERVIEW_CAMERA, pos=pos.tolist(),
                                      xyaxes=look_at_xyaxes(pos, np.array([0.0, 0.15, -0.1])), fovy=55)

        self.world = VirtualWorld(task, len(self.arms), hw.tags, self.gripper_model, seed, face, extend=add_arms)
        self.model, self.data = self.world.model, self.world.data
        m = self.model
        self.dt = 1.0 / self.arms[0].config.control_hz
        self._substeps = max(1, round(self.dt / m.opt.timestep))
        if abs(self._substeps * m.opt.timestep - self.dt) > 1e-9:
            raise ValueError(f"control period {self.dt} s is not a multiple of the physics step {m.opt.timestep} s")
        self._arm_qadr = [np.array([m.joint(f"arm{i}/{j}").qposadr[0] for j in a.spec.joint_names])
                          for i, a in enumerate(self.arms)]
        self._arm_dofadr = [np.array([m.joint(f"arm{i}/{j}").dofadr[0] for j in a.spec.joint_names])
                            for i, a in enumerate(self.arms)]
        self._root_ids = [[m.body(n).id for n in names] for names in self._roots]
        self.T_true_believed = [np.eye(4) for _ in self.arms]
        self._held: dict[str, tuple[int, FloatArray]] = {}  # object -> (the arm it moves with, its pose in that TCP)
        self._gripping: set[tuple[str, int]] = set()  # (object, arm) closed on it now
        self.gripped: dict[str, set[int]] = {}  # object -> every arm that closed on it this episode
        self._T_tcp_prev: list[FloatArray] = []
        self.events: list[tuple[float, str]] = []  # (time, what happened): grasps and releases
        self._renderers: dict[int, object] = {}
        self._scratch = mujoco.MjData(m)
        self._overview: mujoco.Renderer | None = None
        for i, arm in enumerate(self.arms):
            arm.stepper = self.step
            arm.frame_source = self._frame_source(i)

    # --- setup ----------------------------------------------------------------------------------------------
    def reset(self, objects: dict[str, FloatArray]) -> None:
        """Place the task objects (world poses) and pose every arm's gripper and links where the arm is."""
        self.world.reset(objects)
        self.initial_objects = {n: np.array(T, dtype=np.float64) for n, T in objects.items()}
        self._held.clear()
        self._gripping.clear()
        self.gripped.clear()
        self._T_tcp_prev = [self.true_tcp(i) for i in range(len(self.arms))]
        self._pose_arms()
        mujoco.mj_forward(self.model, self.data)

    def clock(self) -> float:
        return self.arms[0].clock()

    def sleep(self, dt: float) -> None:
        self.arms[0].sleep(dt)

    def true_tcp(self, i: int) -> FloatArray:
        """Arm ``i``'s TCP pose in the true world (its believed pose moved with its base)."""
        return self.T_true_believed[i] @ self.arms[i].tcp_pose()

    def object_poses(self) -> dict[str, FloatArray]:
        return {n: self.world.object_pose(n) for n in self.task.object_names}

    def held(self) -> dict[str, int]:
        """Objects held now: name -> arm."""
        return {n: i for n, (i, _) in self._held.items()}

    def move_base(self, i: int, T_delta: FloatArray) -> None:
        """Move arm ``i``'s true base by ``T_delta`` (world frame, applied on the left) without telling the arm."""
        T_delta = np.asarray(T_delta, dtype=np.float64)
        self.T_true_believed[i] = T_delta @ self.T_true_believed[i]
        m = self.model
        for b in self._root_ids[i]:
            R = Rotation.from_quat(m.body_quat[b], scalar_first=True).as_matrix()
            T = T_delta @ se3.make_T(R, m.body_pos[b].copy())
            m.body_pos[b] = T[:3, 3]
            m.body_quat[b] = Rotation.from_matrix(T[:3, :3]).as_quat(scalar_first=True)
        self._T_tcp_prev[i] = self.true_tcp(i)
        self.events.append((self.clock(), f"arm {i} base moved by {np.round(T_delta[:3, 3], 3).tolist()} m"))

    # --- stepping -------------------------------------------------------------------------------------------
    def step(self, n_ticks: int) -> None:
        """Advance the whole world ``n_ticks`` control ticks (every arm's motion, physics, sensing)."""
        m, d = self.model, self.data
        for _ in range(n_ticks):
            for a in self.arms:
                a.advance()
            self._pose_arms()
            self._grasp_update()
            for _ in range(self._substeps):
                self._pose_held()
                for i in range(len(self.arms)):
                    d.qvel[self._arm_dofadr[i]] = 0.0
                mujoco.mj_step(m, d)
            self._pose_arms()
            self._pose_held()
            mujoco.mj_kinematics(m, d)
            for a in self.arms:
                a.sense()

    def _pose_arms(self) -> None:
        for i, a in enumerate(self.arms):
            self.data.qpos[self._arm_qadr[i]] = a.q
            self.world.set_gripper(i, self.true_tcp(i) @ self.T_tcp_cam, a.width)

    def _pose_held(self) -> None:
        for name, (i, T_tcp_obj) in self._held.items():
            self.world.set_object(name, self.true_tcp(i) @ T_tcp_obj)

    def _grasp_update(self) -> None:
        now = self.clock()
        for i, a in enumerate(self.arms):
            T_tcp = self.true_tcp(i)
            T_prev = self._T_tcp_prev[i]
            self._T_tcp_prev[i] = T_tcp
            for name, (arm_i, T_tcp_obj) in list(self._held.items()):
                if arm_i != i:
                    continue
                g = self.grippables[name]
                if a.width > g.grip_width + g.open_tol:
                    del self._held[name]
                    T_obj = T_tcp @ T_tcp_obj
                    omega = Rotation.from_matrix(T_tcp[:3, :3] @ T_prev[:3, :3].T).as_rotvec() / self.dt
                    v = (T_tcp[:3, 3] - T_prev[:3, 3]) / self.dt + np.cross(omega, T_obj[:3, 3] - T_tcp[:3, 3])
                    self.world.set_object(name, T_obj)
                    self.world.set_object_velocity(name, v, omega)
                    self.events.append((now, f"arm {i} released {name} at {np.linalg.norm(v):.2f} m/s"))
            for name, g in self.grippables.items():
                if a.width > g.grip_width + g.close_tol:
                    self._gripping.discard((name, i))
                    continue
                if (name, i) in self._gripping:
                    continue
                T_obj = self.world.object_pose(name)
                p = se3.transform_points(se3.inv(T_obj), T_tcp[:3, 3][None])[0]
                if _segment_distance(p, np.array(g.p0), np.array(g.p1)) <= g.reach_tol:
                    self._gripping.add((name, i))
                    self.gripped.setdefault(name, set()).add(i)
                    if name not in self._held:  # a second gripper on a held object co-holds it
                        self._held[name] = (i, se3.inv(T_tcp) @ T_obj)
                    self.events.append((now, f"arm {i} grasped {name}"))

    # --- cameras --------------------------------------------------------------------------------------------
    def _frame_source(self, i: int) -> Callable[[int, float], tuple[Callable[[], NDArray[np.uint8]] | None,
                                                                     dict[str, FloatArray] | None]]:
        def source(k: int, t_cap: float) -> tuple[Callable[[], NDArray[np.uint8]] | None, dict[str, FloatArray]]:
            T_cam_world = se3.inv(self.true_tcp(i) @ self.T_tcp_cam)
            scene = {n: T_cam_world @ self.world.object_pose(n) for n in self.task.object_names}
            scene[TABLE] = T_cam_world.copy()
            render = None
            if self._wrist_cfg is not None:
                snap = (self.data.qpos.copy(), self.data.mocap_pos.copy(), self.data.mocap_quat.copy())
                render = self._lazy_render(i, snap)
            return render, scene

        return source

    def _lazy_render(self, i: int, snap: tuple[FloatArray, FloatArray, FloatArray]) -> Callable[[], NDArray[np.uint8]]:
        def render() -> NDArray[np.uint8]:
            return self.render_wrist(i, snap)

        return render

    def render_wrist(self, i: int, snap: tuple[FloatArray, FloatArray, FloatArray] | None = None
                     ) -> NDArray[np.uint8]:
        """Arm ``i``'s wrist fisheye image (H, W, 3) now, or at a snapshot (qpos, mocap_pos, mocap_quat)."""
        from umi_ops.sim.render import FisheyeRenderer

        cfg = self._wrist_cfg
        if cfg is None:
            raise RuntimeError("this SimWorld renders no wrist images: give wrist_size")
        r = self._renderers.get(i)
        if r is None:
            r = FisheyeRenderer(self.model, i, cfg.intrinsics, self.gripper_model, cfg.face_size,
                                math.radians(cfg.fov_deg / 2))
            self._renderers[i] = r
        d = self._scratch
        if snap is None:
            snap = (self.data.qpos, self.data.mocap_pos, self.data.mocap_quat)
        d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = snap
        mujoco.mj_forward(self.model, d)
        return np.asarray(r.render(d))  # type: ignore[attr-defined]

    def render_overview(self) -> NDArray[np.uint8]:
        """The third-person view (H, W, 3) now."""
        if self._overview is None:
            w, h = self.overview_size
            self._overview = mujoco.Renderer(self.model, h, w)
        self._overview.update_scene(self.data, camera=OVERVIEW_CAMERA)
        return self._overview.render()

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()  # type: ignore[attr-defined]
        self._renderers.clear()
        if self._overview is not None:
            self._overview.close()
            self._overview = None
        for a in self.arms:
            a.close()


__all__ = ["TABLE", "Grippable", "SimWorld", "look_at_xyaxes"]
