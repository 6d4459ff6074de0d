"""UMI's dynamic task: toss objects into bins placed beyond the arm's reach.

Two small cubes lie on the table in front of the demonstrator (world -y side, facing +y); two open
bins stand on a lower side table (0.3 m below the table top) past the far edge, y ~ 0.64 m: more
than a metre from a robot base at the near edge, beyond its reach. Cube ``k`` goes into bin ``k``. Each toss: reach over the cube, grasp it from above, lift
and wind up, then one fast forward-and-up swing that releases the cube at its peak speed; the cube
flies with the gripper's velocity at the release (:attr:`Attachment.release_velocity`).

The planner (:func:`toss_keys`) works from a start pose and the objects' poses, so the hand-held
demonstrator (:meth:`DynamicToss.plan_demo`) and the robot's scripted policy share it.
Success is counted per object: a cube resting inside its bin (:func:`objects_in_bins`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from umi_ops import se3
from umi_ops.sim import textures
from umi_ops.sim.motion import DenseTrajectory, PoseKey, hand_noise, orientation, pose_plan
from umi_ops.sim.scene import SceneAssets, vec
from umi_ops.sim.tasks.base import Attachment, DemoPlan, EpisodeEnd, FloatArray, TaskOutcome
from umi_ops.sim.tasks.common import travel_time

GRAVITY = 9.81
CUBE_HALF = 0.021
N_OBJECTS = 2
OBJECTS = tuple(f"cube{k}" for k in range(N_OBJECTS))
BINS = tuple(f"bin{k}" for k in range(N_OBJECTS))
BIN_INNER_HALF = (0.13, 0.13)  # inner half sizes along x, y (m)
BIN_WALL_HEIGHT = 0.09
BIN_WALL = 0.008
BIN_Y = 0.6  # bin centres, world y (the table's far edge is at 0.45)
BIN_X = (-0.17, 0.17)
BIN_Z = -0.45  # the bins stand on a lower side table past the far edge
STAND_Y = (0.47, 0.82)  # its extent along y
CUBE_COLOURS = ((0.85, 0.15, 0.12, 1.0), (0.12, 0.3, 0.85, 1.0))


@dataclass(frozen=True)
class TossParams:
    """Shape of one toss (world frame, metres, seconds, radians).

    The swing: from rest at the wind-up, accelerate for ``accel_s`` along the throw direction to the release
    point at the release speed (fingers open there), then stop within ``decel_s``."""

    release_y: float = 0.15  # release point, world y
    release_z: float = 0.5
    elevation: float = math.radians(15.0)  # of the release velocity
    accel_s: float = 0.6
    decel_s: float = 0.25
    grasp_pitch: float = 1.25  # camera pitch while grasping (pi/2 looks straight down)
    swing_pitch: float = 0.9
    tempo: float = 1.0  # scales every slow segment


def bin_centre(k: int) -> FloatArray:
    return np.array([BIN_X[k], BIN_Y, BIN_Z])


def release_speed(release: FloatArray, target: FloatArray, elevation: float) -> float:
    """Speed (m/s) at ``elevation`` that carries a projectile from ``release`` to ``target`` (both world)."""
    d = float(np.linalg.norm(target[:2] - release[:2]))
    dz = float(target[2] - release[2])
    denom = 2.0 * math.cos(elevation) ** 2 * (d * math.tan(elevation) - dz)
    if denom <= 0:
        raise ValueError(f"no ballistic path from {release} to {target} at {math.degrees(elevation):.0f} deg")
    return math.sqrt(GRAVITY * d * d / denom)


W_OPEN = 0.078
W_GRIP = 2 * CUBE_HALF - 0.003


def toss_keys(start: FloatArray, start_width: float, cubes: list[FloatArray], params: TossParams,
              rng: np.random.Generator | None = None) -> tuple[list[PoseKey], list[tuple[int, float, float]]]:
    """Pose keys that toss ``cubes[k]`` (world poses) into bin ``k`` from the TCP pose ``start`` (4x4) and
    width ``start_width``; and per cube ``(k, t_closed, t_release)`` in the keys' timing (:func:`pose_plan`)."""
    p = params
    jitter = (lambda lo, hi: float(rng.uniform(lo, hi))) if rng is not None else (lambda lo, hi: 0.5 * (lo + hi))
    keys = [PoseKey(np.asarray(start, dtype=np.float64), start_width, hold=0.2)]
    t = 0.2
    events: list[tuple[int, float, float]] = []
    here = keys[0].T[:3, 3]

    def add(k: PoseKey) -> None:
        nonlocal t
        keys.append(k)
        t += k.duration + k.hold

    for k, T_cube in enumerate(cubes):
        c = T_cube[:3, 3]
        yaw_c = float(Rotation.from_matrix(T_cube[:3, :3]).as_euler("xyz")[2])
        # the fingers close across a pair of faces: the cube's yaw modulo a quarter turn, nearest to 0
        yaw_g = (yaw_c + math.pi / 4) % (math.pi / 2) - math.pi / 4
        grasp = c + np.array([0.0, 0.0, CUBE_HALF * 0.3])
        pre = grasp + np.array([0.0, -0.03, 0.09])
        target = bin_centre(k) + np.array([0.0, 0.0, CUBE_HALF])
        release = np.array([c[0] + 0.4 * (target[0] - c[0]), p.release_y, p.release_z])
        v = release_speed(release, target, p.elevation)
        heading = math.atan2(target[1] - release[1], target[0] - release[0])
        u = np.array([math.cos(heading) * math.cos(p.elevation), math.sin(heading) * math.cos(p.elevation),
                      math.sin(p.elevation)])
        wind = release - 0.5 * v * p.accel_s * u  # constant-acceleration distance; the quintic keeps it
        stop = release + 0.5 * v * p.decel_s * u
        yaw_s = heading - math.pi / 2  # look along the throw
        lift = grasp + np.array([0.0, 0.0, 0.12])
        tm = p.tempo
        add(PoseKey.at(pre, yaw_g, p.grasp_pitch, W_OPEN, duration=_travel(here, pre, rng, tm), hold=0.05))
        add(PoseKey.at(grasp, yaw_g, p.grasp_pitch, W_OPEN, duration=0.6 * tm, hold=jitter(0.05, 0.15)))
        add(PoseKey.at(grasp, yaw_g, p.grasp_pitch, W_GRIP, duration=0.4 * tm, hold=0.1))
        t_closed = t - 0.05
        add(PoseKey.at(lift, yaw_g, p.grasp_pitch, W_GRIP, duration=0.6 * tm))
        add(PoseKey.at(wind, yaw_s, p.swing_pitch, W_GRIP, duration=1.0 * tm, hold=jitter(0.15, 0.3)))
        add(PoseKey.at(release, yaw_s, p.swing_pitch, W_GRIP, duration=p.accel_s, velocity=tuple(v * u)))
        events.append((k, t_closed, t))
        add(PoseKey.at(stop, yaw_s, p.swing_pitch, W_OPEN, duration=p.decel_s, hold=0.15))
        here = stop
    return keys, events


def _travel(a: FloatArray, b: FloatArray, rng: np.random.Generator | None, tempo: float) -> float:
    if rng is not None:
        return travel_time(a, b, rng, tempo)
    return max(0.5, float(np.linalg.norm(b - a)) / 0.25) * tempo


def toss_motion(keys: list[PoseKey], releases: list[tuple[int, float, float]]) -> DenseTrajectory:
    """The dense motion of :func:`toss_keys`, the fingers opening within 0.05 s at each release (not over the
    whole stop)."""
    traj = pose_plan(keys)
    w = traj.width.copy()
    for _, _, t_rel in releases:
        after = (traj.t >= t_rel) & (traj.t < t_rel + 0.3)
        w[after] = np.maximum(w[after], np.minimum(W_OPEN, W_GRIP + (traj.t[after] - t_rel) / 0.05 * (W_OPEN - W_GRIP)))
    return DenseTrajectory(t=traj.t, p_tcp=traj.p_tcp, R=traj.R, width=w)


def objects_in_bins(objects: dict[str, FloatArray]) -> list[bool]:
    """Per cube: does it rest inside its bin (centre within the inner walls, below the walls' top)?"""
    out = []
    for k, name in enumerate(OBJECTS):
        p = objects[name][:3, 3]
        d = np.abs(p[:2] - bin_centre(k)[:2])
        out.append(bool(d[0] < BIN_INNER_HALF[0] and d[1] < BIN_INNER_HALF[1] and p[2] < BIN_Z + BIN_WALL_HEIGHT))
    return out


class DynamicToss:
    name: str = "dynamic_toss"
    description: str = "toss each cube into its bin"
    gripper_counts: tuple[int, ...] = (1,)
    object_names: tuple[str, ...] = OBJECTS
    clear_far_edge: bool = True  # the cubes fly over the table's far edge

    def objects_xml(self, assets: SceneAssets, rng: np.random.Generator) -> str:
        assets.texture("bins", textures.rich_texture(int(rng.integers(1 << 30)), 256,
                                                    palette=((90, 140, 90), (220, 220, 200), (40, 70, 40))))
        assets.material("stand", (0.45, 0.38, 0.3, 1))
        parts = []
        sy0, sy1 = STAND_Y
        parts.append(f'<geom name="bin_stand" type="box" size="0.45 {(sy1 - sy0) / 2} 0.02" '
                     f'pos="0 {(sy0 + sy1) / 2} {BIN_Z - 0.02}" material="stand"/>')
        hx, hy = BIN_INNER_HALF
        h, w = BIN_WALL_HEIGHT / 2, BIN_WALL / 2
        for k, name in enumerate(BINS):
            x = BIN_X[k]
            walls = [((0, -(hy + w), h), (hx + BIN_WALL, w, h)), ((0, hy + w, h), (hx + BIN_WALL, w, h)),
                     ((-(hx + w), 0, h), (w, hy, h)), ((hx + w, 0, h), (w, hy, h)),
                     ((0, 0, 0.003), (hx, hy, 0.003))]
            geoms = "\n".join(f'  <geom type="box" size="{vec(s)}" pos="{vec(q)}" material="bins"/>' for q, s in walls)
            parts.append(f'<body name="{name}" pos="{x} {BIN_Y} {BIN_Z}">\n{geoms}\n</body>')
        for k, name in enumerate(OBJECTS):
            rgba = " ".join(str(c) for c in CUBE_COLOURS[k])
            parts.append(f"""<body name="{name}" pos="{0.1 * (2 * k - 1)} 0 {CUBE_HALF}">
  <freejoint name="{name}"/>
  <geom name="{name}_geom" type="box" size="{CUBE_HALF} {CUBE_HALF} {CUBE_HALF}" rgba="{rgba}" mass="0.05" friction="0.9 0.01 0.001"/>
</body>""")
        return "\n".join(parts)

    def rest_poses(self) -> dict[str, FloatArray]:
        return {name: se3.translation(0.12 * (2 * k - 1), 0.05, CUBE_HALF) for k, name in enumerate(OBJECTS)}

    def sample_objects(self, rng: np.random.Generator) -> dict[str, FloatArray]:
        """Random initial cube poses in front of the demonstrator (or robot)."""
        out = {}
        for k, name in enumerate(OBJECTS):
            xy = np.array([(2 * k - 1) * rng.uniform(0.07, 0.16), rng.uniform(-0.12, -0.02)])
            out[name] = se3.make_T(Rotation.from_euler("z", rng.uniform(-0.4, 0.4)), np.array([*xy, CUBE_HALF]))
        return out

    def plan_demo(self, rng: np.random.Generator, demo_index: int, n_grippers: int, T_cam_tcp: FloatArray) -> DemoPlan:
        if n_grippers != 1:
            raise ValueError(f"task {self.name} is single-handed; use --grippers 1")
        objects = self.sample_objects(rng)
        p0 = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.3, -0.22), rng.uniform(0.18, 0.24)])
        start = se3.make_T(orientation(float(rng.uniform(-0.2, 0.2)), float(rng.uniform(0.5, 0.7)), 0.0), p0)
        params = TossParams(tempo=float(rng.uniform(0.9, 1.15)), release_z=float(rng.uniform(0.48, 0.52)))
        keys, rel = toss_keys(start, 0.07, [objects[n] for n in OBJECTS], params, rng)
        keys[-1] = PoseKey(keys[-1].T, keys[-1].width, keys[-1].duration, hold=1.2)
        traj = toss_motion(keys, rel)
        dp, dr = hand_noise(traj.t, rng, scale=0.3)
        traj = DenseTrajectory(t=traj.t, p_tcp=traj.p_tcp + dp,
                               R=traj.R @ Rotation.from_euler("xyz", dr).as_matrix(), width=traj.width)
        attachments = [Attachment(OBJECTS[k], 0, t_on, t_off, release_velocity=True) for k, t_on, t_off in rel]
        return DemoPlan(trajectories=[traj], initial_objects=objects, attachments=attachments,
                        info={"release_z": params.release_z, "n_objects": N_OBJECTS})

    def robot_plan(self, start: list[FloatArray], width: list[float], objects: dict[str, FloatArray],
                   params: TossParams | None = None) -> list[DenseTrajectory]:
        keys, releases = toss_keys(start[0], width[0], [objects[n] for n in OBJECTS], params or TossParams())
        return [toss_motion(keys, releases)]

    def check(self, end: EpisodeEnd) -> TaskOutcome:
        """Per cube: in its bin; the episode succeeds when every cube is."""
        objects = dict(end.objects)
        inside = objects_in_bins(objects)
        where = ", ".join(f"{name} {'in' if ok else 'not in'} its bin at {np.round(objects[name][:3, 3], 2).tolist()}"
                          for name, ok in zip(OBJECTS, inside, strict=True))
        return TaskOutcome(all(inside), len(inside), sum(inside), where)
