"""UMI's first task: put the espresso cup upright on the saucer with its handle to the left.

The demonstrator stands at the world's -y side facing +y; "left" is world -x. When the
handle starts facing away from its goal (pointing right, so that a half turn is needed),
half of those demos turn the cup clockwise and half counter-clockwise: the multimodal
case of the paper. Other demos start with the handle within a quarter turn of its goal
and take the short way.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from umi_ops import se3
from umi_ops.sim import textures
from umi_ops.sim.motion import Keyframe, keyframe_motion
from umi_ops.sim.scene import SceneAssets, vec
from umi_ops.sim.tasks.base import Attachment, DemoPlan, FloatArray
from umi_ops.sim.tasks.common import arrival_times, travel_time

CUP_RADIUS = 0.032
CUP_HALF_HEIGHT = 0.042
SAUCER_RADIUS = 0.072
SAUCER_HALF_HEIGHT = 0.005
HANDLE_GOAL_YAW = np.pi  # handle along world -x


class CupArrangement:
    name: str = "cup_arrangement"
    gripper_counts: tuple[int, ...] = (1,)
    object_names: tuple[str, ...] = ("cup", "saucer")

    def objects_xml(self, assets: SceneAssets, rng: np.random.Generator) -> str:
        assets.texture("cup", textures.rich_texture(int(rng.integers(1 << 30)), 256,
                                                   palette=((236, 234, 228), (40, 90, 160), (200, 60, 40))))
        assets.material("cup_inner", (0.9, 0.88, 0.85, 1))
        assets.texture("saucer", textures.rich_texture(int(rng.integers(1 << 30)), 256,
                                                      palette=((60, 120, 170), (230, 230, 220), (30, 60, 90))))
        h, r = CUP_HALF_HEIGHT, CUP_RADIUS
        handle = [  # a squared-off loop on the cup's +x side
            ((r + 0.014, 0, h + 0.018), (0.004, 0.005, 0.016)),
            ((r + 0.006, 0, h + 0.032), (0.010, 0.005, 0.004)),
            ((r + 0.006, 0, h + 0.004), (0.010, 0.005, 0.004)),
        ]
        hx = "\n".join(
            f'<geom type="box" size="{vec(s)}" pos="{vec(p)}" material="cup" mass="0.01"/>' for p, s in handle
        )
        return f"""
<body name="cup" pos="-0.2 0.15 0">
  <freejoint name="cup"/>
  <geom name="cup_body" type="cylinder" size="{r} {h}" pos="0 0 {h}" material="cup" mass="0.12" friction="0.8 0.01 0.001"/>
  <geom type="cylinder" size="{r - 0.004} 0.001" pos="0 0 {2 * h + 0.0005}" material="cup_inner" contype="0" conaffinity="0" mass="0"/>
  {hx}
</body>
<body name="saucer" pos="0.2 0.15 0">
  <freejoint name="saucer"/>
  <geom name="saucer_plate" type="cylinder" size="{SAUCER_RADIUS} {SAUCER_HALF_HEIGHT}" pos="0 0 {SAUCER_HALF_HEIGHT}" material="saucer" mass="0.2" friction="0.8 0.01 0.001"/>
</body>"""

    def rest_poses(self) -> dict[str, FloatArray]:
        return {
            "cup": se3.make_T(Rotation.from_euler("z", HANDLE_GOAL_YAW), np.array([0.2, 0.14, 2 * SAUCER_HALF_HEIGHT])),
            "saucer": se3.translation(0.2, 0.14, 0.0),
        }

    def plan_demo(self, rng: np.random.Generator, demo_index: int, n_grippers: int, T_cam_tcp: FloatArray) -> DemoPlan:
        if n_grippers != 1:
            raise ValueError(f"task {self.name} is single-handed; use --grippers 1 (or the box_lift task for 2)")
        cup_xy = np.array([rng.uniform(-0.28, -0.13), rng.uniform(0.06, 0.2)])
        saucer_xy = np.array([rng.uniform(0.14, 0.27), rng.uniform(0.04, 0.2)])
        away = demo_index % 2 == 0
        if away:
            psi0 = HANDLE_GOAL_YAW + np.pi + rng.uniform(-0.35, 0.35)
            direction = "ccw" if (demo_index // 2) % 2 == 0 else "cw"
            delta = np.angle(np.exp(1j * (HANDLE_GOAL_YAW - psi0)))
            if direction == "ccw" and delta < 0:
                delta += 2 * np.pi
            if direction == "cw" and delta > 0:
                delta -= 2 * np.pi
        else:
            psi0 = HANDLE_GOAL_YAW + rng.choice([-1, 1]) * rng.uniform(0.5, 1.5)
            delta = float(np.angle(np.exp(1j * (HANDLE_GOAL_YAW - psi0))))
            direction = "ccw" if delta > 0 else "cw"
        tempo = rng.uniform(0.85, 1.2)
        grasp_z = 2 * CUP_HALF_HEIGHT - 0.028
        place_z = 2 * SAUCER_HALF_HEIGHT + grasp_z + 0.003
        a0 = rng.uniform(-0.25, 0.25)  # approach heading
        pitch_g = rng.uniform(0.9, 1.05)
        start = np.array([rng.uniform(-0.12, 0.12), rng.uniform(-0.3, -0.22), rng.uniform(0.16, 0.24)])
        cup_top = np.array([*cup_xy, grasp_z])
        back = 0.04 * np.array([-np.sin(a0), -np.cos(a0), 0.0])  # approach from the demonstrator's side
        pre = cup_top + back + np.array([0, 0, 0.07])
        lift = cup_top + np.array([0, 0, 0.09])
        over = np.array([*saucer_xy, place_z + 0.08])
        place = np.array([*saucer_xy, place_z])
        retreat = place + np.array([0, -0.1, 0.12])
        w_open, w_grip = 0.078, 2 * CUP_RADIUS - 0.003
        roll0 = rng.uniform(-0.1, 0.1)
        kf = [
            Keyframe(tuple(start), rng.uniform(-0.2, 0.2), rng.uniform(0.5, 0.7), roll0, rng.uniform(0.05, 0.078),
                     hold=rng.uniform(0.4, 0.8)),
            Keyframe(tuple(pre), a0, pitch_g, 0.0, w_open, duration=travel_time(start, pre, rng, tempo), hold=0.1),
            Keyframe(tuple(cup_top), a0, pitch_g, 0.0, w_open, duration=0.7 * tempo, hold=rng.uniform(0.1, 0.3)),
            Keyframe(tuple(cup_top), a0, pitch_g, 0.0, w_grip, duration=0.45 * tempo, hold=0.15),
            Keyframe(tuple(lift), a0, pitch_g - 0.1, 0.0, w_grip, duration=0.7 * tempo),
            Keyframe(tuple(over), a0 + delta, pitch_g - 0.1, 0.0, w_grip,
                     duration=(travel_time(lift, over, rng, tempo) + 0.5 * abs(delta)) * 1.0, hold=0.1),
            Keyframe(tuple(place), a0 + delta, pitch_g, 0.0, w_grip, duration=0.75 * tempo, hold=rng.uniform(0.1, 0.3)),
            Keyframe(tuple(place), a0 + delta, pitch_g, 0.0, w_open, duration=0.4 * tempo, hold=0.1),
            Keyframe(tuple(retreat), a0 + delta * 0.9, 0.6, 0.0, w_open, duration=0.9 * tempo,
                     hold=rng.uniform(0.5, 0.8)),
        ]
        traj = keyframe_motion(kf, rng)
        arrive = arrival_times(kf)
        t_on = arrive[3] + 0.05  # fingers closed on the cup
        t_off = arrive[7] - 0.3  # fingers start to open
        cup0 = se3.make_T(Rotation.from_euler("z", psi0), np.array([*cup_xy, 0.0]))
        return DemoPlan(
            trajectories=[traj],
            initial_objects={"cup": cup0, "saucer": se3.translation(float(saucer_xy[0]), float(saucer_xy[1]), 0.0)},
            attachments=[Attachment("cup", 0, t_on, t_off)],
            info={
                "handle_start_yaw": float(psi0),
                "turn": float(delta),
                "turn_direction": direction,
                "handle_started_away": bool(away),
                "cup_start_xy": cup_xy.tolist(),
                "saucer_xy": saucer_xy.tolist(),
            },
        )
