"""Small planning helpers shared by tasks."""

from __future__ import annotations

import math

import numpy as np

from umi_ops.sim.motion import Keyframe, PoseKey


def travel_time(a: np.ndarray, b: np.ndarray, rng: np.random.Generator, tempo: float) -> float:
    """Seconds a person takes to move the gripper from ``a`` to ``b`` (0.18-0.32 m/s, at least 0.5 s)."""
    dist = float(np.linalg.norm(np.asarray(b) - np.asarray(a)))
    return max(0.5, dist / float(rng.uniform(0.18, 0.32))) * tempo


def arrival_times(keyframes: list[Keyframe]) -> list[float]:
    """When each keyframe is reached (before its hold), in :func:`keyframe_motion`'s timing."""
    out = [keyframes[0].hold]
    t = keyframes[0].hold
    for k in keyframes[1:]:
        t += k.duration
        out.append(t)
        t += k.hold
    out[0] = 0.0
    return out


def key(p: np.ndarray, yaw: float, pitch: float, width: float, duration: float = 1.0, hold: float = 0.0,
        roll: float = 0.0) -> PoseKey:
    """A :class:`PoseKey` from a position and the virtual gripper's yaw/pitch/roll convention."""
    return PoseKey.at(p, yaw, pitch, width, duration, hold, roll)


def yaw_of(T: np.ndarray) -> float:
    """Heading (rad) of an object's x axis in the table plane."""
    return math.atan2(T[1, 0], T[0, 0])


def robot_travel(a: np.ndarray, b: np.ndarray, speed: float = 0.25) -> float:
    """Seconds the scripted robot takes from ``a`` to ``b`` (at ``speed`` m/s, at least 0.6 s)."""
    return max(0.6, float(np.linalg.norm(np.asarray(b) - np.asarray(a))) / speed)
