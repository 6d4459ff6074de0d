"""The arm and camera interfaces the latency-matched controller drives (docs/DESIGN.md section 7).

Two backends implement them: :mod:`deploy.sim_arm` (a MuJoCo arm stepped in simulated time) and
:mod:`deploy.franky_backend` (a Franka FR3 through franky-control). The controller sees nothing else of a robot.

Frames and units (docs/DESIGN.md section 4): metres, radians, seconds. Poses ``T_a_b`` (4x4) map points
in frame ``b`` to frame ``a``. ``world`` is the table tag frame; ``base`` the arm's base frame; the
TCP is the fingertip midpoint with the camera frame's orientation. ``T_world_base`` is where the
backend stands in the world (its placement, calibrated or configured); a backend that only knows
``T_base_tcp`` (a real controller) converts waypoints with it.

Time: every time here is float seconds on the *controller clock*, the one :meth:`Arm.clock`
returns (a monotonic clock for a real backend, the simulation time for the simulator). A timestamp
on a state or frame is the time the controller *received* it; capture times are the controller's
business (receive time minus the measured latency, :mod:`deploy.latency`). Backends add no latency
correction of their own.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from umi_ops import se3

if TYPE_CHECKING:
    from deploy.trajectory import PoseTrajectory, ScalarTrajectory

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ArmState:
    """One proprioception sample of an arm and its gripper.

    q: (n_joints,) rad; T_world_tcp, T_world_base: (4, 4); gripper_width: m (inner faces of the fingertips).
    t_receive: controller-clock seconds at which the controller received the sample.
    t_measured: when the backend's robot controller stamped the sample, on the controller clock, if the
    backend can say (a clock-synchronised robot); None otherwise. Used only to measure the
    proprioception latency (:func:`deploy.latency.calibrate_latency`), never to control.
    """

    q: FloatArray
    T_world_tcp: FloatArray
    T_world_base: FloatArray
    gripper_width: float
    t_receive: float
    t_measured: float | None = None

    @property
    def T_base_tcp(self) -> FloatArray:
        return se3.inv(self.T_world_base) @ self.T_world_tcp


@dataclass(frozen=True)
class CameraFrame:
    """One wrist-camera frame as the controller receives it.

    frame_idx: the camera's running frame counter; t_receive: controller-clock seconds of receipt.
    image: (H, W, 3) uint8, or None while the backend renders nothing.
    displayed_time: the time shown by a time display the camera looks at (UMI's rolling QR code),
    in controller-clock seconds, or None when there is none in view: it is how the camera latency is
    measured (receive time minus displayed time). The true capture time is not part of a frame.
    """

    frame_idx: int
    t_receive: float
    image: NDArray[np.uint8] | None = None
    displayed_time: float | None = None
    # simulator only: what a perfect detector would see at the capture (name -> T_cam_obj 4x4, "table" = the
    # table tag frame); scripted policies read it, learned ones never do
    scene: Mapping[str, FloatArray] | None = field(default=None, repr=False, compare=False)
    # a backend that renders on demand (the simulator) puts the renderer of this frame here
    render: Callable[[], NDArray[np.uint8]] | None = field(default=None, repr=False, compare=False)

    def get_image(self) -> NDArray[np.uint8] | None:
        """The frame's image: ``image``, else rendered now by ``render`` (and kept), else None."""
        if self.image is not None:
            return self.image
        if self.render is None:
            return None
        img = self.render()
        object.__setattr__(self, "image", img)
        return img


@runtime_checkable
class Arm(Protocol):
    """A robot arm with a parallel gripper, driven by timestamped TCP and width targets.

    The backend keeps a trajectory of targets and interpolates it (TCP pose: linear position, slerp
    rotation; width: linear) at its own control rate. :meth:`schedule_waypoints` replaces the part of
    that trajectory from the first new waypoint's time on with the new waypoints (UMI's
    ``schedule_waypoint`` semantics); after the last waypoint the arm holds it. Waypoints whose time is
    already past on :meth:`clock` at the call are dropped by the backend (the controller drops them
    first, so that it can say so). The backend enforces its joint position, velocity and acceleration
    limits; it does not know the latencies the controller compensates for.
    """

    robot: str  # the robot model, a key of umi_ops.kinematics.robots (e.g. "ur5e", "franka")

    def connect(self) -> None:
        """Open the connection (a real arm) or build the model (the simulator); idempotent."""

    def close(self) -> None:
        """Release the connection; the arm holds its pose."""

    def clock(self) -> float:
        """Seconds on the controller clock (monotonic)."""

    def sleep(self, dt: float) -> None:
        """Let ``dt`` seconds of controller-clock time pass (a real backend sleeps; the simulator steps)."""

    def read_state(self) -> ArmState:
        """The newest proprioception sample received."""

    def state_history(self, window_s: float) -> list[ArmState]:
        """Samples received within the last ``window_s`` seconds, oldest first (the backend's ring buffer)."""

    def schedule_waypoints(self, T_world_tcp: FloatArray, t: FloatArray) -> int:
        """Schedule TCP targets ``T_world_tcp`` (K, 4, 4) at controller-clock times ``t`` (K,), increasing.

        Returns how many were accepted (those not already in the past)."""

    def schedule_gripper(self, width: FloatArray, t: FloatArray) -> int:
        """Schedule gripper widths ``width`` (K,) m at controller-clock times ``t`` (K,); returns the accepted count."""

    def stop(self, reason: str) -> None:
        """Stop now: hold the current pose and width, discard every scheduled target, refuse new ones.

        ``reason`` is kept (``stop_reason``) and logged."""

    @property
    def stop_reason(self) -> str | None:
        """Why :meth:`stop` was called, or None while the arm runs."""


@runtime_checkable
class Camera(Protocol):
    """A wrist camera whose frames arrive late (capture to receipt latency, with jitter)."""

    def read_camera(self) -> CameraFrame | None:
        """The newest frame received, or None before the first."""

    def recent_frames(self, n: int) -> list[CameraFrame]:
        """The ``n`` newest frames received (fewer at the start), oldest first."""


class StateHistory(ABC):
    """What an :class:`Arm` implementation shares: the states it received, newest last, in ``_states`` (a
    bounded deque it appends to), read through :meth:`read_state` and :meth:`state_history`. The class provides
    ``clock()`` and ``_require()`` (raises unless connected)."""

    _states: deque[ArmState]

    @abstractmethod
    def clock(self) -> float:
        """Seconds on the arm's clock."""

    @abstractmethod
    def _require(self) -> None:
        """Raise unless connected."""

    def read_state(self) -> ArmState:
        self._require()
        return self._states[-1]

    def state_history(self, window_s: float) -> list[ArmState]:
        self._require()
        t_min = self.clock() - window_s
        return [s for s in list(self._states) if s.t_receive >= t_min]  # a copy: another thread may append


def check_schedule(T_world_tcp: FloatArray | None, width: FloatArray | None, t: FloatArray) -> None:
    """Validate a schedule's shapes and times (for backends); raises ValueError with what came."""
    t = np.asarray(t, dtype=np.float64)
    if t.ndim != 1:
        raise ValueError(f"times must be (K,), got shape {t.shape}")
    if T_world_tcp is not None and np.shape(T_world_tcp) != (len(t), 4, 4):
        raise ValueError(f"T_world_tcp must be ({len(t)}, 4, 4) to match the times, got {np.shape(T_world_tcp)}")
    if width is not None and np.shape(width) != (len(t),):
        raise ValueError(f"width must be ({len(t)},) to match the times, got {np.shape(width)}")
    if len(t) > 1 and not np.all(np.diff(t) > 0):
        raise ValueError(f"waypoint times must increase strictly, got {t.tolist()}")
    for name, a in (("T_world_tcp", T_world_tcp), ("width", width), ("times", t)):
        if a is not None and not np.all(np.isfinite(a)):
            raise ValueError(f"{name} must be finite")


def schedule_poses(traj: PoseTrajectory, T_world_tcp: FloatArray, t: FloatArray, now: float, stopped: bool) -> int:
    """A backend's :meth:`Arm.schedule_waypoints`: validate, then merge into ``traj`` unless the arm is stopped."""
    T, tt = np.asarray(T_world_tcp, dtype=np.float64), np.asarray(t, dtype=np.float64)
    check_schedule(T, None, tt)
    return 0 if stopped else traj.schedule(T, tt, now)


def schedule_widths(traj: ScalarTrajectory, width: FloatArray, t: FloatArray, now: float, stopped: bool,
                    max_width: float) -> int:
    """A backend's :meth:`Arm.schedule_gripper`: validate, clip to ``[0, max_width]``, merge unless stopped."""
    w, tt = np.asarray(width, dtype=np.float64), np.asarray(t, dtype=np.float64)
    check_schedule(None, w, tt)
    return 0 if stopped else traj.schedule(np.clip(w, 0.0, max_width), tt, now)
