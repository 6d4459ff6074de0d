"""Timestamped target trajectories (TCP poses, gripper widths), as an arm backend interpolates them.

Both hold their end values outside their knots. :meth:`PoseTrajectory.schedule` implements the waypoint
update of :class:`deploy.arm.Arm`: it keeps the knots before ``now`` (history, which a latency-delayed
tracker still samples), adds the trajectory's own value at ``now``, and appends the new knots after
``now`` (UMI's ``PoseTrajectoryInterpolator.schedule_waypoint``, without its speed limit). Times are
controller-clock seconds. Rotation interpolation is slerp through MuJoCo's quaternion helpers (about
10x faster per sample than building a scipy ``Slerp``), checked against scipy in the tests.
"""

from __future__ import annotations

import bisect

import mujoco
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def mat_to_quat(R: FloatArray) -> FloatArray:
    """(3, 3) rotation -> (4,) unit quaternion, scalar first."""
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    return q


def quat_slerp(q0: FloatArray, q1: FloatArray, s: float) -> FloatArray:
    """Slerp from ``q0`` (s = 0) to ``q1`` (s = 1) along the shorter arc; quaternions (4,) scalar first."""
    v = np.empty(3)
    mujoco.mju_subQuat(v, q1, q0)  # q0 * quat(v) = q1, v the rotation vector in q0's frame (shorter arc)
    q = q0.copy()
    mujoco.mju_quatIntegrate(q, v, float(s))
    return q


def interp_pose(T0: FloatArray, T1: FloatArray, s: float) -> FloatArray:
    """The pose a fraction ``s`` of the way from ``T0`` to ``T1`` (4x4 each): linear position, slerp rotation."""
    q = quat_slerp(mat_to_quat(T0[:3, :3]), mat_to_quat(T1[:3, :3]), s)
    return _pose(q, (1 - s) * T0[:3, 3] + s * T1[:3, 3])


def _pose(q: FloatArray, p: FloatArray) -> FloatArray:
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, q)
    T = np.eye(4)
    T[:3, :3] = R.reshape(3, 3)
    T[:3, 3] = p
    return T


class PoseTrajectory:
    """Timestamped TCP poses (4x4), sampled by linear position and slerp rotation; holds the ends."""

    def __init__(self, T0: FloatArray, t0: float) -> None:
        T0 = np.asarray(T0, dtype=np.float64)
        self.t: list[float] = [float(t0)]
        self.p: list[FloatArray] = [T0[:3, 3].copy()]
        self.q: list[FloatArray] = [mat_to_quat(T0[:3, :3])]

    def sample(self, t: float) -> FloatArray:
        i = bisect.bisect_right(self.t, t)
        if i == 0:
            return _pose(self.q[0], self.p[0])
        if i == len(self.t):
            return _pose(self.q[-1], self.p[-1])
        s = (t - self.t[i - 1]) / (self.t[i] - self.t[i - 1])
        return _pose(quat_slerp(self.q[i - 1], self.q[i], s), (1 - s) * self.p[i - 1] + s * self.p[i])

    def schedule(self, T: FloatArray, t: FloatArray, now: float) -> int:
        """Replace the trajectory after ``now`` by the knots ``T`` (K, 4, 4) at ``t`` (K,) later than ``now``;
        earlier ones are dropped. Returns how many were kept."""
        keep = np.asarray(t) > now
        if not np.any(keep):
            return 0
        here = self.sample(now)
        i = bisect.bisect_left(self.t, now)
        self.t, self.p, self.q = self.t[:i] + [now], self.p[:i] + [here[:3, 3]], self.q[:i] + [mat_to_quat(here[:3, :3])]
        for Ti, ti in zip(np.asarray(T)[keep], np.asarray(t)[keep], strict=True):
            self.t.append(float(ti))
            self.p.append(Ti[:3, 3].copy())
            self.q.append(mat_to_quat(Ti[:3, :3]))
        return int(np.count_nonzero(keep))

    def forget_before(self, t: float) -> None:
        """Drop knots older than ``t`` except the last one before it (sampling at ``>= t`` is unchanged)."""
        i = bisect.bisect_left(self.t, t) - 1
        if i > 0:
            del self.t[:i], self.p[:i], self.q[:i]


class ScalarTrajectory:
    """Timestamped scalars (gripper width, m), linear between knots, holding the ends; as :class:`PoseTrajectory`."""

    def __init__(self, w0: float, t0: float) -> None:
        self.t: list[float] = [float(t0)]
        self.w: list[float] = [float(w0)]

    def sample(self, t: float) -> float:
        return float(np.interp(t, self.t, self.w))

    def schedule(self, w: FloatArray, t: FloatArray, now: float) -> int:
        keep = np.asarray(t) > now
        if not np.any(keep):
            return 0
        here = self.sample(now)
        i = bisect.bisect_left(self.t, now)
        self.t, self.w = self.t[:i] + [now], self.w[:i] + [here]
        self.t += [float(x) for x in np.asarray(t)[keep]]
        self.w += [float(x) for x in np.asarray(w)[keep]]
        return int(np.count_nonzero(keep))

    def forget_before(self, t: float) -> None:
        i = bisect.bisect_left(self.t, t) - 1
        if i > 0:
            del self.t[:i], self.w[:i]
