"""Fake arm and camera on a fake clock, with an analytic TCP trajectory, for exact controller tests."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from deploy.arm import ArmState, CameraFrame
from deploy.latency import LatencyCalibration
from umi_ops import se3


class FakeClock:
    def __init__(self, t: float = 10.0) -> None:
        self.t = t


class FakeArm:
    """TCP moving at constant linear (v m/s) and angular (omega rad/s about world z) velocity; width linear.

    States are measured every 2 ms and received ``proprio_s`` later. Scheduled targets are recorded."""

    robot = "ur5e"

    def __init__(self, clock: FakeClock, proprio_s: float = 0.003, rate_hz: float = 500.0,
                 p0: tuple[float, float, float] = (0.1, -0.2, 0.3), v: tuple[float, float, float] = (0.05, -0.02, 0.01),
                 omega: float = 0.4, w0: float = 0.03, w_rate: float = 0.002) -> None:
        self.c = clock
        self.proprio_s, self.rate = proprio_s, rate_hz
        self.p0, self.v, self.omega, self.w0, self.w_rate = np.array(p0), np.array(v), omega, w0, w_rate
        self.R0 = Rotation.from_rotvec([math.pi, 0.0, 0.0])  # pointing down
        self.poses: list[tuple[np.ndarray, np.ndarray]] = []
        self.widths: list[tuple[np.ndarray, np.ndarray]] = []
        self._stop: str | None = None
        self.T_world_base = np.eye(4)

    def pose(self, t: float) -> np.ndarray:
        return se3.make_T(Rotation.from_rotvec([0, 0, self.omega * t]) * self.R0, self.p0 + self.v * t)

    def width(self, t: float) -> float:
        return self.w0 + self.w_rate * t

    def _state(self, k: int) -> ArmState:
        t = k / self.rate
        return ArmState(q=np.zeros(6), T_world_tcp=self.pose(t), T_world_base=self.T_world_base,
                        gripper_width=self.width(t), t_receive=t + self.proprio_s, t_measured=t)

    def connect(self) -> None: ...
    def close(self) -> None: ...

    def clock(self) -> float:
        return self.c.t

    def sleep(self, dt: float) -> None:
        self.c.t += dt

    def read_state(self) -> ArmState:
        return self._state(math.floor((self.c.t - self.proprio_s) * self.rate + 1e-9))

    def state_history(self, window_s: float) -> list[ArmState]:
        k1 = math.floor((self.c.t - self.proprio_s) * self.rate + 1e-9)
        k0 = math.ceil((self.c.t - window_s - self.proprio_s) * self.rate - 1e-9)
        return [self._state(k) for k in range(k0, k1 + 1)]

    def schedule_waypoints(self, T_world_tcp: np.ndarray, t: np.ndarray) -> int:
        assert np.all(np.isfinite(T_world_tcp)), "a non-finite target reached the arm"
        self.poses.append((np.array(T_world_tcp), np.array(t)))
        return len(t)

    def schedule_gripper(self, width: np.ndarray, t: np.ndarray) -> int:
        assert np.all(np.isfinite(width)), "a non-finite width reached the arm"
        self.widths.append((np.array(width), np.array(t)))
        return len(t)

    def stop(self, reason: str) -> None:
        self._stop = self._stop or reason

    @property
    def stop_reason(self) -> str | None:
        return self._stop


class FakeCamera:
    """Frames captured every 1/fps from ``phase_s``, received ``latency_s`` later; none captured from ``stall_at``."""

    def __init__(self, clock: FakeClock, latency_s: float = 0.12, fps: float = 60.0, phase_s: float = 0.0) -> None:
        self.c, self.latency_s, self.fps, self.phase_s = clock, latency_s, fps, phase_s
        self.stall_at = math.inf

    def capture_time(self, k: int) -> float:
        return self.phase_s + k / self.fps

    def _newest(self) -> int:
        t_cap = min(self.c.t - self.latency_s, self.stall_at - 1e-9)
        return math.floor((t_cap - self.phase_s) * self.fps + 1e-9)

    def _frame(self, k: int) -> CameraFrame:
        t = self.capture_time(k)
        return CameraFrame(frame_idx=k, t_receive=t + self.latency_s, displayed_time=t)

    def read_camera(self) -> CameraFrame | None:
        return self._frame(self._newest())

    def recent_frames(self, n: int) -> list[CameraFrame]:
        k = self._newest()
        return [self._frame(j) for j in range(k - n + 1, k + 1)]


def calibration(arm_s: float = 0.1, gripper_s: float = 0.08, camera_s: float = 0.12, proprio_s: float = 0.003
                ) -> LatencyCalibration:
    return LatencyCalibration(robot="ur5e", arm_s=arm_s, gripper_s=gripper_s, camera_s=camera_s, proprio_s=proprio_s)
