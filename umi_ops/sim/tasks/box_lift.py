"""A two-handed task: lift a long box by both ends together, carry it and put it down.

Gripper 0 takes the left end approaching along +x, gripper 1 the right end approaching
along -x (fingers close across the box's width). While both hold it the box moves with
gripper 0's TCP and gripper 1's TCP follows the box, so the two hands stay consistent.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from umi_ops import se3
from umi_ops.sim import textures
from umi_ops.sim.motion import DenseTrajectory, Keyframe, PoseKey, hand_noise, keyframe_motion, pose_plan
from umi_ops.sim.scene import SceneAssets, vec
from umi_ops.sim.tasks.base import Attachment, DemoPlan, EpisodeEnd, FloatArray, TaskOutcome, outcome
from umi_ops.sim.tasks.common import arrival_times, key, robot_travel, yaw_of

BOX_HALF = (0.2, 0.026, 0.026)
GRASP_INSET = 0.035  # TCP this far inboard of each box end
#: The robot episode: carry the box by CARRY (m, table frame) at LIFT (m) above the table; success when it rests
#: there within TOL (m), level within 5 deg, after both grippers held it and let go.
CARRY = (0.06, -0.04)
LIFT = 0.12
TOL = 0.02


def carry_target(box0: FloatArray) -> FloatArray:
    """Where the robot episode must put the box that started at ``box0``."""
    T = box0.copy()
    T[:2, 3] += np.array(CARRY)
    return T


def _robot_grasp(T_box: FloatArray, arm: int) -> FloatArray:
    side = -1 if arm == 0 else 1
    local = np.array([side * (BOX_HALF[0] - GRASP_INSET), 0.0, 0.012])
    return se3.transform_points(T_box, local[None])[0]


class BoxLift:
    name: str = "box_lift"
    description: str = "lift the long box with both hands, carry it and put it down"
    gripper_counts: tuple[int, ...] = (2,)
    object_names: tuple[str, ...] = ("box",)

    def objects_xml(self, assets: SceneAssets, rng: np.random.Generator) -> str:
        assets.texture("box", textures.rich_texture(int(rng.integers(1 << 30)), 512))
        return f"""
<body name="box" pos="0 0.15 {BOX_HALF[2]}">
  <freejoint name="box"/>
  <geom name="box_geom" type="box" size="{vec(BOX_HALF)}" material="box" mass="0.3" friction="0.8 0.01 0.001"/>
</body>"""

    def rest_poses(self) -> dict[str, FloatArray]:
        return {"box": se3.translation(0.0, 0.2, BOX_HALF[2])}

    def plan_demo(self, rng: np.random.Generator, demo_index: int, n_grippers: int, T_cam_tcp: FloatArray) -> DemoPlan:
        if n_grippers != 2:
            raise ValueError(f"task {self.name} needs two grippers; use --grippers 2")
        yaw_b = rng.uniform(-0.15, 0.15)
        box0 = se3.make_T(Rotation.from_euler("z", yaw_b), np.array([rng.uniform(-0.06, 0.06), rng.uniform(0.1, 0.2),
                                                                     BOX_HALF[2]]))
        lift_h = rng.uniform(0.12, 0.18)
        dxy = np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.05, 0.05)])
        dyaw = rng.uniform(-0.3, 0.3)
        box_up = se3.make_T(Rotation.from_euler("z", yaw_b + dyaw / 2),
                            box0[:3, 3] + np.array([dxy[0] / 2, dxy[1] / 2, lift_h]))
        box1 = se3.make_T(Rotation.from_euler("z", yaw_b + dyaw), box0[:3, 3] + np.array([dxy[0], dxy[1], 0.0]))
        tempo = rng.uniform(0.9, 1.15)
        pitch = rng.uniform(0.6, 0.8)
        w_open, w_grip = 0.078, 2 * BOX_HALF[1] - 0.003
        grasp_z = 0.012  # TCP above the box centre
        durations = [rng.uniform(1.3, 1.7) * tempo, 0.6 * tempo, 0.45 * tempo, 1.1 * tempo, 1.1 * tempo, 0.4 * tempo,
                     0.9 * tempo]
        holds = [rng.uniform(0.5, 0.8), 0.1, 0.15, 0.3, 0.15, 0.1, 0.6]
        trajs: list[DenseTrajectory] = []
        noise_shared = None
        for g, side in ((0, -1), (1, 1)):
            heading = yaw_b + (-np.pi / 2 if side < 0 else np.pi / 2)  # look along the box towards its centre

            def tcp_on(box: FloatArray, dyaw_box: float, side: int = side) -> tuple[np.ndarray, float]:
                local = np.array([side * (BOX_HALF[0] - GRASP_INSET), 0.0, grasp_z])
                return se3.transform_points(box, local[None])[0], dyaw_box

            grasp_p, _ = tcp_on(box0, 0.0)
            up_p, _ = tcp_on(box_up, 0.0)
            down_p, _ = tcp_on(box1, 0.0)
            out_dir = np.array([side * np.cos(yaw_b), side * np.sin(yaw_b), 0.0])
            start = grasp_p + out_dir * rng.uniform(0.12, 0.18) + np.array([0, -rng.uniform(0.1, 0.15), rng.uniform(0.1, 0.16)])
            pre = grasp_p + out_dir * 0.05 + np.array([0, 0, 0.05])
            retreat = down_p + out_dir * 0.1 + np.array([0, -0.05, 0.12])
            kf = [
                Keyframe(tuple(start), heading, 0.5, 0.0, 0.06, hold=holds[0]),
                Keyframe(tuple(pre), heading, pitch, 0.0, w_open, duration=durations[0], hold=holds[1]),
                Keyframe(tuple(grasp_p), heading, pitch, 0.0, w_open, duration=durations[1], hold=holds[2]),
                Keyframe(tuple(grasp_p), heading, pitch, 0.0, w_grip, duration=durations[2], hold=holds[3]),
                Keyframe(tuple(up_p), heading + dyaw / 2, pitch, 0.0, w_grip, duration=durations[3], hold=holds[4]),
                Keyframe(tuple(down_p), heading + dyaw, pitch, 0.0, w_grip, duration=durations[4], hold=holds[5]),
                Keyframe(tuple(down_p), heading + dyaw, pitch, 0.0, w_open, duration=durations[5], hold=0.1),
                Keyframe(tuple(retreat), heading + dyaw, 0.55, 0.0, w_open, duration=durations[6], hold=holds[6]),
            ]
            tr = keyframe_motion(kf, rng, noise=0.0)
            arrive = arrival_times(kf)
            t_on, t_off = arrive[3] + 0.05, arrive[6] - 0.3
            # Hand noise: independent outside the carry, shared (rigid) translation while both hold the box.
            if noise_shared is None:
                noise_shared = hand_noise(tr.t, rng)
            dp_own, dr_own = hand_noise(tr.t, rng)
            n = min(len(tr.t), len(noise_shared[0]))
            carry = ((tr.t[:n] > t_on - 0.3) & (tr.t[:n] < t_off + 0.3)).astype(float)
            w = np.convolve(carry, np.ones(301) / 301, mode="same")[:, None]
            p = tr.p_tcp[:n] + w * noise_shared[0][:n] + (1 - w) * dp_own[:n]
            R = tr.R[:n] @ Rotation.from_euler("xyz", (1 - w) * dr_own[:n]).as_matrix()
            trajs.append(DenseTrajectory(t=tr.t[:n], p_tcp=p, R=R, width=tr.width[:n]))
            if g == 0:
                attach = Attachment("box", 0, t_on, t_off)
        return DemoPlan(
            trajectories=trajs,
            initial_objects={"box": box0},
            attachments=[attach],
            info={"lift_height": float(lift_h), "box_turn": float(dyaw)},
        )

    def robot_plan(self, start: list[FloatArray], width: list[float],
                   objects: dict[str, FloatArray]) -> list[DenseTrajectory]:
        b0 = objects["box"]
        b1 = carry_target(b0)
        yaw_b = yaw_of(b0)
        w_open, w_grip = 0.078, 2 * BOX_HALF[1] - 0.003
        pitch = 0.7
        t_pre = max(robot_travel(start[i][:3, 3], _robot_grasp(b0, i)) for i in range(2))
        plans = []
        for i in range(2):
            side = -1 if i == 0 else 1
            heading = yaw_b + side * np.pi / 2  # look along the box towards its centre
            out = np.array([side * np.cos(yaw_b), side * np.sin(yaw_b), 0.0])
            g0, g1 = _robot_grasp(b0, i), _robot_grasp(b1, i)
            up = 0.5 * (g0 + g1) + np.array([0.0, 0.0, LIFT])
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

    def check(self, end: EpisodeEnd) -> TaskOutcome:
        b, goal = end.objects["box"], carry_target(np.asarray(end.initial["box"]))
        off = float(np.linalg.norm(b[:2, 3] - goal[:2, 3]))
        tilt = float(np.arccos(np.clip(b[2, 2], -1.0, 1.0)))
        checks = {"held by both grippers": end.gripped.get("box", set()) == {0, 1}, "released": "box" not in end.held,
                  "at the target": off < TOL, "level": tilt < np.radians(5.0),
                  "on the table": abs(b[2, 3] - BOX_HALF[2]) < 0.01}
        return outcome(checks, f"{off * 1000:.0f} mm from the target, tilt {np.degrees(tilt):.1f} deg")
