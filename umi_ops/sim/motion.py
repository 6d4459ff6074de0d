"""Human-like hand motion for the virtual demonstrator.

A motion is a chain of keyframes (TCP position, yaw/pitch/roll of the camera, finger
width) joined by minimum-jerk segments (zero velocity and acceleration at every keyframe,
so the path is C2 and its IMU is physical), plus band-limited hand noise (slow drift and
a faint tremor). Everything is sampled densely (1 kHz) once; frames, IMU samples and
physics steps read the dense arrays.

Orientation convention: yaw = heading of the camera's optical axis in the world xy-plane
(0 = looking along world +y, positive = counter-clockwise seen from above), pitch = how
far the optical axis points down, roll = rotation about the optical axis.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from umi_ops import se3

FloatArray = NDArray[np.float64]
DENSE_RATE_HZ = 1000.0

# Camera looking along world +y, x along world +x, y (image down) along world -z.
_R_LEVEL = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def orientation(yaw: FloatArray | float, pitch: FloatArray | float, roll: FloatArray | float) -> FloatArray:
    """Camera rotation(s) ``R_world_cam`` (…,3,3) from yaw/pitch/roll (rad)."""
    yaw, pitch, roll = np.broadcast_arrays(np.asarray(yaw, float), np.asarray(pitch, float), np.asarray(roll, float))
    Rz = Rotation.from_euler("z", yaw.reshape(-1, 1)).as_matrix()
    Rp = Rotation.from_euler("x", -pitch.reshape(-1, 1)).as_matrix()
    Rr = Rotation.from_euler("z", roll.reshape(-1, 1)).as_matrix()
    R = Rz @ _R_LEVEL @ Rp @ Rr
    return R.reshape(*yaw.shape, 3, 3)


@dataclass(frozen=True)
class Keyframe:
    """Hold ``hold`` seconds at this pose after arriving; ``duration`` is the travel time to it."""

    p: tuple[float, float, float]  # TCP position, world (m)
    yaw: float
    pitch: float
    roll: float
    width: float  # finger opening (m)
    duration: float = 1.0
    hold: float = 0.0


@dataclass
class DenseTrajectory:
    """A gripper's motion sampled at ``DENSE_RATE_HZ``: TCP poses in the world and finger width."""

    t: FloatArray  # (N,) seconds from the start of the rollout
    p_tcp: FloatArray  # (N,3) world
    R: FloatArray  # (N,3,3) R_world_cam (= R_world_tcp)
    width: FloatArray  # (N,)

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def index(self, t: float | FloatArray) -> NDArray[np.intp]:
        i = np.rint(np.asarray(t) * DENSE_RATE_HZ).astype(np.intp)
        return np.clip(i, 0, len(self.t) - 1)

    def T_world_tcp(self, t: float | FloatArray) -> FloatArray:
        """Pose(s) at time(s) ``t`` (nearest dense sample, 0.5 ms)."""
        i = self.index(t)
        return se3.make_T(self.R[i], self.p_tcp[i])

    def T_world_cam(self, t: float | FloatArray, T_cam_tcp: FloatArray) -> FloatArray:
        return self.T_world_tcp(t) @ se3.inv(T_cam_tcp)

    def width_at(self, t: float | FloatArray) -> FloatArray:
        return self.width[self.index(t)]

    def camera_arrays(self, T_cam_tcp: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Dense camera positions (N,3) and rotations (N,3,3) in the world."""
        T_tcp_cam = se3.inv(T_cam_tcp)
        p_cam = self.p_tcp + np.einsum("nij,j->ni", self.R, T_tcp_cam[:3, 3])
        return p_cam, self.R @ T_tcp_cam[:3, :3]


def min_jerk(s: FloatArray) -> FloatArray:
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s * s)


@dataclass(frozen=True)
class PoseKey:
    """Reach pose ``T`` (4x4) and finger ``width`` (m) after ``duration`` s moving at ``velocity`` (m/s, (3,),
    the TCP's linear velocity on arrival; zero stops there), then hold ``hold`` s (only when at rest)."""

    T: FloatArray
    width: float
    duration: float = 1.0
    hold: float = 0.0
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @classmethod
    def at(cls, p: FloatArray | tuple[float, ...], yaw: float, pitch: float, width: float, duration: float = 1.0,
           hold: float = 0.0, roll: float = 0.0, velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> PoseKey:
        """From a TCP position and the :func:`orientation` yaw / pitch / roll."""
        return cls(se3.make_T(orientation(yaw, pitch, roll), np.asarray(p, dtype=np.float64)), width, duration, hold,
                   velocity)


def _quintic(s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Quintic Hermite basis with zero end accelerations: (start pos, start vel, end pos, end vel) weights."""
    s2, s3 = s * s, s * s * s
    return (1 - 10 * s3 + 15 * s3 * s - 6 * s3 * s2, s - 6 * s3 + 8 * s3 * s - 3 * s3 * s2,
            10 * s3 - 15 * s3 * s + 6 * s3 * s2, -4 * s3 + 7 * s3 * s - 3 * s3 * s2)


def pose_plan(keys: list[PoseKey]) -> DenseTrajectory:
    """Join ``keys`` (the first is the start, at rest) at :data:`DENSE_RATE_HZ`: positions by quintic Hermite
    segments with each key's arrival velocity (minimum-jerk between keys at rest), rotations by the shortest
    arc eased by the minimum-jerk profile, widths by the minimum-jerk profile."""
    from scipy.spatial.transform import Slerp

    if len(keys) < 2:
        raise ValueError(f"a plan needs at least 2 keys, got {len(keys)}")
    t_end = keys[0].hold + sum(max(k.duration, 1e-3) + k.hold for k in keys[1:])
    n = int(np.floor(t_end * DENSE_RATE_HZ)) + 1
    t = np.arange(n) / DENSE_RATE_HZ
    p = np.repeat(keys[0].T[:3, 3][None], n, axis=0)
    R = np.repeat(keys[0].T[:3, :3][None], n, axis=0)
    w = np.full(n, keys[0].width)
    cursor = keys[0].hold
    for a, b in itertools.pairwise(keys):
        dur = max(b.duration, 1e-3)
        sel = t >= cursor
        s = np.clip((t[sel] - cursor) / dur, 0.0, 1.0)
        h00, h10, h01, h11 = _quintic(s)
        p[sel] = (h00[:, None] * a.T[:3, 3] + h10[:, None] * dur * np.asarray(a.velocity) + h01[:, None] * b.T[:3, 3]
                  + h11[:, None] * dur * np.asarray(b.velocity))
        m = np.clip(min_jerk(s), 0.0, 1.0)
        w[sel] = a.width + m * (b.width - a.width)
        R[sel] = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([a.T[:3, :3], b.T[:3, :3]])))(m).as_matrix()
        cursor += dur + b.hold
    return DenseTrajectory(t=t, p_tcp=p, R=R, width=w)


def keyframe_motion(keyframes: list[Keyframe], rng: np.random.Generator, noise: float = 1.0) -> DenseTrajectory:
    """Join keyframes with minimum-jerk segments; yaw is unwrapped as given (its sign picks the turn)."""
    if len(keyframes) < 2:
        raise ValueError(f"a motion needs at least 2 keyframes, got {len(keyframes)}")
    t_knots = [0.0]
    for k in keyframes[1:]:
        t_knots.append(t_knots[-1] + max(k.duration, 1e-3))
        t_knots.append(t_knots[-1] + k.hold)
    # Hold the first keyframe briefly, as a person does after pressing record.
    t0_hold = keyframes[0].hold
    total = t0_hold + t_knots[-1]
    n = int(np.floor(total * DENSE_RATE_HZ)) + 1
    t = np.arange(n) / DENSE_RATE_HZ
    vals = np.array([[*k.p, k.yaw, k.pitch, k.roll, k.width] for k in keyframes])
    out = np.repeat(vals[:1], n, axis=0)
    cursor = t0_hold
    for a, b in zip(range(len(keyframes) - 1), range(1, len(keyframes)), strict=True):
        dur = max(keyframes[b].duration, 1e-3)
        sel = t >= cursor
        s = min_jerk((t[sel] - cursor) / dur)[:, None]
        out[sel] = vals[a] + s * (vals[b] - vals[a])
        cursor += dur + keyframes[b].hold
    p = out[:, :3]
    ypr = out[:, 3:6]
    width = out[:, 6]
    if noise > 0:
        dp, dr = hand_noise(t, rng, scale=noise)
        p = p + dp
        ypr = ypr + dr
    return DenseTrajectory(t=t, p_tcp=p, R=orientation(ypr[:, 0], ypr[:, 1], ypr[:, 2]), width=np.clip(width, 0, None))


def hand_noise(t: FloatArray, rng: np.random.Generator, scale: float = 1.0) -> tuple[FloatArray, FloatArray]:
    """Smooth hand noise: position (N,3) m and yaw/pitch/roll (N,3) rad; a few mm, a fraction of a degree."""
    dp = np.zeros((len(t), 3))
    dr = np.zeros((len(t), 3))
    for _ in range(5):  # slow drift, 0.2-1.5 Hz
        f = rng.uniform(0.2, 1.5, 3)
        ph = rng.uniform(0, 2 * np.pi, 3)
        dp += rng.normal(0, 0.0012, 3) * np.sin(2 * np.pi * f * t[:, None] + ph)
        dr += rng.normal(0, 0.0025, 3) * np.sin(2 * np.pi * rng.uniform(0.2, 1.5, 3) * t[:, None] + ph)
    for _ in range(3):  # physiological tremor, 7-11 Hz, tens of micrometres
        f = rng.uniform(7, 11, 3)
        dp += rng.normal(0, 0.00006, 3) * np.sin(2 * np.pi * f * t[:, None] + rng.uniform(0, 6.3, 3))
        dr += rng.normal(0, 0.0002, 3) * np.sin(2 * np.pi * f * t[:, None] + rng.uniform(0, 6.3, 3))
    return scale * dp, scale * dr


def spline_motion(
    t_way: FloatArray, p_way: FloatArray, target_way: FloatArray, width: float, rng: np.random.Generator
) -> DenseTrajectory:
    """A scan: camera-eye waypoints and look-at targets joined by C2 splines (clamped, still at both ends).

    ``p_way`` are *camera* positions; the returned trajectory is of the TCP (the caller's
    ``T_cam_tcp`` is applied later by :meth:`DenseTrajectory.T_world_cam`). Here TCP and camera
    share orientation, so the TCP positions are derived with the default UMI offset by the caller.
    """
    n = int(np.floor(t_way[-1] * DENSE_RATE_HZ)) + 1
    t = np.arange(n) / DENSE_RATE_HZ
    eye = CubicSpline(t_way, p_way, bc_type="clamped")(t)
    # Spline the viewing direction, not the look-at point: far and near targets would make the
    # interpolated point swing under the camera (a flip about the optical axis at the nadir).
    fwd_way = np.asarray(target_way, float) - np.asarray(p_way, float)
    fwd_way /= np.linalg.norm(fwd_way, axis=1, keepdims=True)
    fwd = CubicSpline(t_way, fwd_way, bc_type="clamped")(t)
    fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
    dp, dr = hand_noise(t, rng, scale=0.7)
    eye = eye + dp
    z = fwd
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=2)  # columns: camera axes in the world
    R = R @ Rotation.from_euler("xyz", dr).as_matrix()
    return DenseTrajectory(t=t, p_tcp=eye, R=R, width=np.full(n, width))


def append_excursion(traj: DenseTrajectory, target: FloatArray, travel_s: float = 1.6, hold_s: float = 0.6
                     ) -> DenseTrajectory:
    """``traj`` followed by a trip of its last TCP pose to ``target`` (world, m) and back: minimum-jerk
    out and back, ``hold_s`` there and after the return; orientation and width held. A planted fault
    (a demonstrator reaching past where a robot could follow)."""
    p0, R0, w0 = traj.p_tcp[-1], traj.R[-1], traj.width[-1]
    n = round((2 * travel_s + 2 * hold_s) * DENSE_RATE_HZ)
    t = np.arange(1, n + 1) / DENSE_RATE_HZ
    s = min_jerk(t / travel_s) - min_jerk((t - travel_s - hold_s) / travel_s)
    p = p0 + s[:, None] * (np.asarray(target, dtype=float) - p0)
    return DenseTrajectory(t=np.r_[traj.t, traj.t[-1] + t], p_tcp=np.vstack([traj.p_tcp, p]),
                           R=np.concatenate([traj.R, np.repeat(R0[None], n, axis=0)]),
                           width=np.r_[traj.width, np.full(n, w0)])


def cam_to_tcp(traj: DenseTrajectory, T_cam_tcp: FloatArray) -> DenseTrajectory:
    """Reinterpret a trajectory whose positions are the camera's as one of the TCP."""
    p = traj.p_tcp + np.einsum("nij,j->ni", traj.R, T_cam_tcp[:3, 3])
    return DenseTrajectory(t=traj.t, p_tcp=p, R=traj.R, width=traj.width)
