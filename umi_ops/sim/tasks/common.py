"""Small planning helpers shared by tasks."""

from __future__ import annotations

import numpy as np

from umi_ops.sim.motion import Keyframe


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
