"""UMI's first task: put the espresso cup upright on the saucer with its handle to the left.

The demonstrator stands at the world's -y side facing +y; "left" is world -x. One initial-state
distribution (:func:`sample_objects`) and one start region (:data:`START`) serve both the hand-held
demonstrations and the robot deployments (deploy.tasks), so a policy is evaluated where it was taught.

How the demonstrator does it (:meth:`CupArrangement.plan_demo`), the way a person who knows a robot
must repeat it would: look at the cup from above, turn the wrist by half the handle's error while
going down to grasp, lift, turn the other half while carrying the cup to the saucer, put it down and
let go. Sharing the turn keeps every heading within a quarter turn of the line from the start to the
cup, which both arms (UR5e, FR3) follow from their default base (a full half turn during the carry
would not be). When the handle starts more than 150 deg from its goal, the turn direction alternates
between demos (clockwise and counter-clockwise): the multimodal case of the paper. Otherwise the
short way.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from umi_ops import se3
from umi_ops.sim import textures
from umi_ops.sim.motion import DenseTrajectory, Keyframe, PoseKey, keyframe_motion, pose_plan
from umi_ops.sim.scene import SceneAssets, vec
from umi_ops.sim.tasks.base import Attachment, DemoPlan, EpisodeEnd, FloatArray, TaskOutcome, outcome
from umi_ops.sim.tasks.common import arrival_times, key, robot_travel, travel_time, yaw_of

CUP_RADIUS = 0.032
CUP_HALF_HEIGHT = 0.042
SAUCER_RADIUS = 0.072
SAUCER_HALF_HEIGHT = 0.005
HANDLE_GOAL_YAW = np.pi  # handle along world -x
GRASP_Z = 2 * CUP_HALF_HEIGHT - 0.028  # TCP height of the grasp, 28 mm below the rim
PLACE_Z = 2 * SAUCER_HALF_HEIGHT + GRASP_Z + 0.004  # TCP height when the cup is put down on the saucer
W_OPEN, W_GRIP = 0.078, 2 * CUP_RADIUS - 0.003  # finger widths (m): open, holding the cup
MULTIMODAL_TURN = np.radians(150.0)  # handle errors beyond this are turned either way
#: The success check (UMI's rubric): upright within UPRIGHT_TOL, on the saucer, the handle within HANDLE_TOL of
#: the left (world -x: the robot stands on the demonstrator's side of the table), released.
HANDLE_TOL = np.radians(15.0)
UPRIGHT_TOL = np.radians(12.0)

#: Where an episode starts: TCP position (m), heading yaw, pitch (rad), finger width (m) of
#: :func:`umi_ops.sim.motion.orientation`. Robots start exactly here; demonstrations near it.
START = ((0.02, -0.12, 0.22), 0.25, 0.75, 0.07)
#: Ranges of the initial state (table frame, m): cup and saucer centres; the handle yaw is uniform.
CUP_X, CUP_Y = (-0.22, -0.10), (0.04, 0.16)
SAUCER_X, SAUCER_Y = (0.12, 0.22), (0.02, 0.14)


def wrap(a: float) -> float:
    """Angle in [-pi, pi)."""
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def sample_objects(rng: np.random.Generator) -> dict[str, FloatArray]:
    """Initial cup and saucer poses (table frame): the one distribution of demos and deployments."""
    cup_xy = np.array([rng.uniform(*CUP_X), rng.uniform(*CUP_Y)])
    saucer_xy = np.array([rng.uniform(*SAUCER_X), rng.uniform(*SAUCER_Y)])
    psi = rng.uniform(-np.pi, np.pi)
    return {"cup": se3.make_T(Rotation.from_euler("z", psi), np.array([*cup_xy, 0.0])),
            "saucer": se3.translation(float(saucer_xy[0]), float(saucer_xy[1]), 0.0)}


def handle_turn(cup: FloatArray, direction: str | None = None) -> float:
    """The gripper's heading change (rad) that brings the handle of the cup at pose ``cup`` to its goal:
    the short way, or for errors beyond :data:`MULTIMODAL_TURN` the way ``direction`` says ("cw"
    negative, "ccw" positive; None: the short way)."""
    delta = wrap(HANDLE_GOAL_YAW - float(np.arctan2(cup[1, 0], cup[0, 0])))
    if direction is not None and abs(delta) > MULTIMODAL_TURN:
        if direction == "ccw" and delta < 0:
            delta += 2 * np.pi
        elif direction == "cw" and delta > 0:
            delta -= 2 * np.pi
    return delta


def headings(start_xy: FloatArray, cup: FloatArray, delta: float) -> tuple[float, float, float]:
    """(look, grasp, place) headings: towards the cup from the start, then half the turn each side."""
    d = cup[:2, 3] - np.asarray(start_xy)
    a_ref = float(np.arctan2(-d[0], d[1]))
    a_g = a_ref - 0.5 * delta
    return a_ref, a_g, a_g + delta


class CupArrangement:
    name: str = "cup_arrangement"
    description: str = "put the cup on the saucer with its handle to the left"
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
        objects = sample_objects(rng)
        cup0 = objects["cup"]
        cup_xy, saucer_xy = cup0[:2, 3].copy(), objects["saucer"][:2, 3].copy()
        psi0 = float(np.arctan2(cup0[1, 0], cup0[0, 0]))
        direction = "ccw" if (demo_index // 2) % 2 == 0 else "cw"
        delta = handle_turn(cup0, direction)
        direction = "ccw" if delta > 0 else "cw"
        tempo = rng.uniform(0.85, 1.2)
        (sx, sy, sz), s_yaw, s_pitch, s_width = START
        start = np.array([sx + rng.uniform(-0.04, 0.04), sy + rng.uniform(-0.04, 0.04), sz + rng.uniform(-0.03, 0.03)])
        a_ref, a_g, a_p = headings(start[:2], cup0, delta)
        a_g += rng.uniform(-0.08, 0.08)  # the person's grasp heading is not exact; the carry makes up for it
        a_p = a_g + delta
        pitch_g = rng.uniform(0.92, 1.05)

        def look(a: float) -> FloatArray:
            return np.array([-np.sin(a), np.cos(a), 0.0])

        top = np.array([*cup_xy, GRASP_Z])
        above = top - 0.05 * look(a_ref) + np.array([0.0, 0.0, rng.uniform(0.09, 0.11)])
        pre = top - 0.05 * look(a_g) + np.array([0.0, 0.0, 0.06])
        lift = top + np.array([0.0, 0.0, 0.1])
        over = np.array([*saucer_xy, PLACE_Z + 0.08])
        mid = 0.5 * (lift + over)
        place = np.array([*saucer_xy, PLACE_Z])
        retreat = place - 0.08 * look(a_p) + np.array([0.0, 0.0, 0.12])
        turn_s = 0.35 * abs(delta)
        kf = [
            Keyframe(tuple(start), s_yaw + rng.uniform(-0.15, 0.15), s_pitch + rng.uniform(-0.08, 0.08),
                     rng.uniform(-0.05, 0.05), s_width + rng.uniform(-0.01, 0.008), hold=rng.uniform(0.4, 0.7)),
            Keyframe(tuple(above), a_ref, 0.95, 0.0, W_OPEN, duration=travel_time(start, above, rng, tempo),
                     hold=rng.uniform(0.15, 0.3)),
            Keyframe(tuple(pre), a_g, pitch_g, 0.0, W_OPEN, duration=(0.7 + turn_s) * tempo, hold=0.1),
            Keyframe(tuple(top), a_g, pitch_g, 0.0, W_OPEN, duration=0.8 * tempo, hold=rng.uniform(0.1, 0.25)),
            Keyframe(tuple(top), a_g, pitch_g, 0.0, W_GRIP, duration=0.45 * tempo, hold=0.15),
            Keyframe(tuple(lift), a_g, pitch_g - 0.1, 0.0, W_GRIP, duration=0.7 * tempo),
            Keyframe(tuple(mid), a_g + 0.5 * delta, pitch_g - 0.1, 0.0, W_GRIP,
                     duration=(0.5 * travel_time(lift, over, rng, tempo) + 0.5 * turn_s)),
            Keyframe(tuple(over), a_p, pitch_g - 0.1, 0.0, W_GRIP,
                     duration=(0.5 * travel_time(lift, over, rng, tempo) + 0.5 * turn_s), hold=0.1),
            Keyframe(tuple(place), a_p, pitch_g, 0.0, W_GRIP, duration=0.75 * tempo, hold=rng.uniform(0.1, 0.3)),
            Keyframe(tuple(place), a_p, pitch_g, 0.0, W_OPEN, duration=0.4 * tempo, hold=0.1),
            Keyframe(tuple(retreat), a_p, 0.7, 0.0, W_OPEN, duration=0.9 * tempo, hold=rng.uniform(0.5, 0.8)),
        ]
        traj = keyframe_motion(kf, rng)
        arrive = arrival_times(kf)
        t_on = arrive[4] + 0.05  # fingers closed on the cup
        t_off = arrive[9] - 0.3  # fingers start to open
        return DemoPlan(
            trajectories=[traj],
            initial_objects=objects,
            attachments=[Attachment("cup", 0, t_on, t_off)],
            info={
                "handle_start_yaw": psi0,
                "turn": float(delta),
                "turn_direction": direction,
                "handle_started_away": bool(abs(delta) > MULTIMODAL_TURN),
                "cup_start_xy": cup_xy.tolist(),
                "saucer_xy": saucer_xy.tolist(),
            },
        )

    def robot_plan(self, start: list[FloatArray], width: list[float],
                   objects: dict[str, FloatArray]) -> list[DenseTrajectory]:
        T0 = start[0]
        c, s = objects["cup"], objects["saucer"]
        cup_xy, saucer_xy = c[:2, 3], s[:2, 3]
        delta = handle_turn(c)
        _, a_g, a_p = headings(T0[:2, 3], c, delta)  # share the turn between grasp and place
        pitch = 1.0
        look_g = np.array([-np.sin(a_g), np.cos(a_g), 0.0])
        look_p = np.array([-np.sin(a_p), np.cos(a_p), 0.0])
        top = np.array([*cup_xy, GRASP_Z])
        pre = top - 0.05 * look_g + np.array([0.0, 0.0, 0.07])
        lift = top + np.array([0.0, 0.0, 0.1])
        over = np.array([*saucer_xy, PLACE_Z + 0.08])
        place = np.array([*saucer_xy, PLACE_Z])
        retreat = place - 0.08 * look_p + np.array([0.0, 0.0, 0.12])
        mid = 0.5 * (lift + over)
        carry = 0.5 * robot_travel(lift, over) + 0.3 * abs(delta)
        keys = [
            PoseKey(T0, width[0], hold=0.1),
            key(pre, a_g, pitch, W_OPEN, duration=robot_travel(T0[:3, 3], pre), hold=0.1),
            key(top, a_g, pitch, W_OPEN, duration=0.9, hold=0.1),
            key(top, a_g, pitch, W_GRIP, duration=0.5, hold=0.2),
            key(lift, a_g, pitch - 0.1, W_GRIP, duration=0.8),
            key(mid, a_g + 0.5 * delta, pitch - 0.1, W_GRIP, duration=carry),
            key(over, a_p, pitch - 0.1, W_GRIP, duration=carry, hold=0.1),
            key(place, a_p, pitch, W_GRIP, duration=0.8, hold=0.2),
            key(place, a_p, pitch, W_OPEN, duration=0.5, hold=0.1),
            key(retreat, a_p, 0.7, W_OPEN, duration=0.9, hold=0.3),
        ]
        return [pose_plan(keys)]

    def check(self, end: EpisodeEnd) -> TaskOutcome:
        c, s = end.objects["cup"], end.objects["saucer"]
        tilt = float(np.arccos(np.clip(c[2, 2], -1.0, 1.0)))
        off = float(np.linalg.norm(c[:2, 3] - s[:2, 3]))
        on_saucer = off < SAUCER_RADIUS - CUP_RADIUS + 0.012 and s[2, 3] + 0.005 < c[2, 3] < s[2, 3] + 0.03
        handle = wrap(yaw_of(c) - HANDLE_GOAL_YAW)
        checks = {"released": "cup" not in end.held, "upright": tilt < UPRIGHT_TOL, "on the saucer": on_saucer,
                  "handle left": abs(handle) < HANDLE_TOL}
        return outcome(checks, f"tilt {np.degrees(tilt):.1f} deg, {off * 1000:.0f} mm from the saucer centre, "
                               f"handle {np.degrees(handle):+.1f} deg from the left")
