"""The latency-matched controller of docs/DESIGN.md section 7 (UMI's inference-time latency matching).

One cycle: :meth:`LatencyMatchedController.get_obs` assembles an :class:`Observation` in which every stream
carries its capture time (receive time minus its measured latency from the latency file), proprioception
is interpolated to each image's capture time, and, with two arms, the second camera's frames are matched
to the first's by nearest capture time (soft sync). The policy turns it into an :class:`ActionChunk`
(world TCP poses and widths); :meth:`LatencyMatchedController.act` timestamps step ``k`` of the chunk at
``obs.t + k * policy_dt / speed``, sends each actuator's targets ahead by its own execution latency and
drops those whose send time is already past.

Safety, each with a logged :class:`SafetyEvent` and never a bad command sent: non-finite or non-rotation
targets stop the arms; positions outside the workspace box are clamped into it (its floor keeps the TCP
above the table), widths into ``[0, max_width]``; a chunk whose TCP would move faster than
``max_tcp_speed`` / ``max_rot_speed`` (from the measured pose, or between its own steps) is rejected, and
so is a two-arm chunk that brings the TCPs within ``min_tcp_distance``; stale observations (no new camera
frame or state for longer than a threshold) stop the arms.

With ``latency_matching=False`` (the ablation) the latencies are taken as zero: observations are stamped
with their receive times and targets are sent for the time the policy meant.
All times are controller-clock seconds (:meth:`deploy.arm.Arm.clock`); poses are world (table tag) frame.
"""

from __future__ import annotations

import bisect
import logging
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from deploy.arm import Arm, ArmState, Camera, CameraFrame, FloatArray
from deploy.latency import LatencyCalibration
from deploy.trajectory import interp_pose
from umi_ops.config import GripperGeometry
from umi_ops.policy.representation import ActionRepr, actions_to_poses

log = logging.getLogger(__name__)


class SafetyStop(RuntimeError):
    """The controller stopped the arms; the message says why."""


@dataclass(frozen=True)
class SafetyConfig:
    """Limits the controller enforces before anything reaches an arm (world frame, metres, seconds).

    workspace_lo/hi: the box TCP targets are clamped into (z_lo keeps the TCP above the table plane z = 0).
    max_tcp_speed (m/s) / max_rot_speed (rad/s): faster chunks are rejected.
    stale_camera_s / stale_state_s: stop when the newest camera frame / arm state was received longer ago.
    """

    workspace_lo: tuple[float, float, float] = (-0.8, -0.8, 0.005)
    workspace_hi: tuple[float, float, float] = (0.8, 0.8, 0.8)
    max_tcp_speed: float = 1.0
    max_rot_speed: float = 3.0
    max_width: float = GripperGeometry.max_width
    stale_camera_s: float = 0.5
    stale_state_s: float = 0.1
    min_tcp_distance: float = 0.12  # two arms: chunks that bring the TCPs closer than this are rejected

    def __post_init__(self) -> None:
        if not all(lo < hi for lo, hi in zip(self.workspace_lo, self.workspace_hi, strict=True)):
            raise ValueError(f"workspace_lo must be below workspace_hi on every axis, got {self.workspace_lo}, "
                             f"{self.workspace_hi}")
        for name in ("max_tcp_speed", "max_rot_speed", "max_width", "stale_camera_s", "stale_state_s",
                     "min_tcp_distance"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")


@dataclass(frozen=True)
class ControllerConfig:
    """policy_dt: seconds between action steps at speed 1 (the policy's rate); speed: execution speed factor
    (0.5 runs a chunk in twice the time, as UMI runs quasi-static tasks); obs_horizon / obs_dt: number and
    spacing (s, at speed 1) of observation steps. Observations are ``obs_dt / speed`` apart on the clock, as
    actions are ``policy_dt / speed``: at any speed the observation history spans the same stretch of the
    motion as it did in the demonstrations (at 0.5x, steps 0.1 s apart would show half the motion between
    them, a velocity the policy never saw)."""

    policy_dt: float = 0.1
    speed: float = 1.0
    obs_horizon: int = 2
    obs_dt: float = 0.1
    latency_matching: bool = True
    frame_window: int = 64  # newest frames read per camera per cycle: must span (obs_horizon - 1) * obs_dt / speed
    safety: SafetyConfig = field(default_factory=SafetyConfig)

    def __post_init__(self) -> None:
        for name in ("policy_dt", "speed", "obs_dt"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        if self.obs_horizon < 1 or self.frame_window < self.obs_horizon:
            raise ValueError(f"need obs_horizon >= 1 and frame_window >= obs_horizon, got {self.obs_horizon}, "
                             f"{self.frame_window}")


@dataclass(frozen=True)
class RobotObs:
    """One arm's observation, ``To = obs_horizon`` steps, oldest first.

    frames: (To,) camera frames; t_capture: (To,) their capture times; T_world_tcp: (To, 4, 4) and
    gripper_width: (To,) m, the proprioception interpolated to those capture times."""

    frames: tuple[CameraFrame, ...]
    t_capture: FloatArray
    T_world_tcp: FloatArray
    gripper_width: FloatArray


@dataclass(frozen=True)
class Observation:
    """t: the last observation time, the reference capture time of the newest step (with two cameras, the newer
    of their newest frames' capture times is not used: ``t`` is the older one, which both have a frame near);
    t_read: when assembled (controller clock)."""

    t: float
    t_read: float
    robots: tuple[RobotObs, ...]

    @property
    def T_world_current(self) -> FloatArray:
        """(n_robots, 4, 4): each arm's TCP pose at the newest step, the base of relative actions."""
        return np.stack([r.T_world_tcp[-1] for r in self.robots])


@dataclass(frozen=True)
class ActionChunk:
    """World TCP targets (n_robots, Ta, 4, 4) and widths (n_robots, Ta) m; step ``k`` is meant for
    ``obs.t + k * policy_dt / speed``."""

    T_world_tcp: FloatArray
    width: FloatArray

    @classmethod
    def from_policy_action(cls, action: FloatArray, obs: Observation, action_repr: ActionRepr = "relative"
                           ) -> ActionChunk:
        """From a policy's action (Ta, 10 * n_robots) relative to the observation's current TCP poses."""
        T, w = actions_to_poses(action, obs.T_world_current, action_repr)
        return cls(T_world_tcp=T, width=w)


Policy = Callable[[Observation], ActionChunk]

EventKind = Literal["non_finite", "workspace", "width", "speed", "arm_arm", "stale_actions", "stale_camera",
                    "stale_state"]


@dataclass(frozen=True)
class SafetyEvent:
    t: float
    arm: int | None
    kind: EventKind
    action: Literal["clamped", "rejected", "dropped", "stopped"]
    reason: str


@dataclass(frozen=True)
class SendReport:
    """What one :meth:`LatencyMatchedController.act` sent to one arm: the send times (controller clock) of the
    pose and width targets that went out, and how many steps were dropped as already past."""

    arm: int
    pose_times: FloatArray
    width_times: FloatArray
    pose_dropped: int
    width_dropped: int
    rejected: str | None = None


def interpolate_states(t_query: FloatArray, t: FloatArray, T: FloatArray, w: FloatArray
                       ) -> tuple[FloatArray, FloatArray]:
    """Poses (M, 4, 4) and widths (M,) at ``t_query`` (M,) from samples at increasing ``t`` (N,): linear
    position and width, slerp rotation between the two samples around each query; held at the ends."""
    out_T = np.empty((len(t_query), 4, 4))
    out_w = np.interp(t_query, t, w)
    for j, tq in enumerate(t_query):
        i = bisect.bisect_right(t.tolist(), float(tq))
        if i == 0:
            out_T[j] = T[0]
        elif i == len(t):
            out_T[j] = T[-1]
        else:
            out_T[j] = interp_pose(T[i - 1], T[i], float((tq - t[i - 1]) / (t[i] - t[i - 1])))
    return out_T, out_w


def _rotation_angle(Ra: FloatArray, Rb: FloatArray) -> FloatArray:
    c = 0.5 * (np.einsum("...ij,...ij->...", Ra, Rb) - 1.0)
    return np.arccos(np.clip(c, -1.0, 1.0))


class LatencyMatchedController:
    """Drives ``arms`` (one or two) from their wrist ``cameras`` (camera ``i`` on arm ``i``) with each arm's
    :class:`LatencyCalibration`. All arms share the controller clock of ``arms[0]``."""

    def __init__(self, arms: Sequence[Arm], cameras: Sequence[Camera], latencies: Sequence[LatencyCalibration],
                 config: ControllerConfig | None = None) -> None:
        if not 1 <= len(arms) <= 2 or len(cameras) != len(arms) or len(latencies) != len(arms):
            raise ValueError(f"give one or two arms with one camera and one latency calibration each, got "
                             f"{len(arms)} arms, {len(cameras)} cameras, {len(latencies)} calibrations")
        for arm, cal in zip(arms, latencies, strict=True):
            if cal.robot != arm.robot:
                raise ValueError(f"latency calibration of {cal.robot!r} given for a {arm.robot!r} arm")
        self.arms = list(arms)
        self.cameras = list(cameras)
        self.config = config or ControllerConfig()
        self.latencies = list(latencies)
        self.events: list[SafetyEvent] = []
        self.stop_reason: str | None = None

    @classmethod
    def from_latency_files(cls, arms: Sequence[Arm], cameras: Sequence[Camera],
                           latency_files: Sequence[str | os.PathLike[str]], config: ControllerConfig | None = None
                           ) -> LatencyMatchedController:
        """With each arm's latencies read from its ``latency.json`` (:func:`deploy.latency.calibrate_latency`)."""
        return cls(arms, cameras, [LatencyCalibration.read(p) for p in latency_files], config)

    # --- latencies in use (zero without latency matching) -----------------------------------------------
    def _lat(self, i: int, key: str) -> float:
        return float(getattr(self.latencies[i], key)) if self.config.latency_matching else 0.0

    def clock(self) -> float:
        return self.arms[0].clock()

    # --- events and stopping ------------------------------------------------------------------------------
    def _event(self, arm: int | None, kind: EventKind, action: Literal["clamped", "rejected", "dropped", "stopped"],
               reason: str) -> None:
        ev = SafetyEvent(t=self.clock(), arm=arm, kind=kind, action=action, reason=reason)
        self.events.append(ev)
        (log.info if action == "dropped" else log.warning)("arm %s %s (%s): %s", arm, action, kind, reason)

    def stop(self, kind: EventKind, reason: str, arm: int | None = None) -> None:
        """Stop every arm (a bimanual task cannot go on with one) and remember why."""
        self._event(arm, kind, "stopped", reason)
        if self.stop_reason is None:
            self.stop_reason = reason
        for a in self.arms:
            a.stop(reason)

    # --- observation ------------------------------------------------------------------------------------
    def get_obs(self) -> Observation:
        """Every stream at its capture time; raises :class:`SafetyStop` (after stopping the arms) on stale data."""
        if self.stop_reason is not None:
            raise SafetyStop(self.stop_reason)
        cfg, now = self.config, self.clock()
        latest: list[CameraFrame] = []
        for i, cam in enumerate(self.cameras):
            f = cam.read_camera()
            age = math.inf if f is None else now - f.t_receive
            if age > cfg.safety.stale_camera_s:
                what = "no frame yet" if f is None else f"no new frame for {age:.3f} s"
                self.stop("stale_camera", f"camera {i} stale: {what} (limit {cfg.safety.stale_camera_s:g} s)", i)
                raise SafetyStop(self.stop_reason)
            latest.append(f)  # type: ignore[arg-type]
        states: list[list[ArmState]] = []
        obs_dt = cfg.obs_dt / cfg.speed  # clock seconds between observation steps
        span = (cfg.obs_horizon - 1) * obs_dt
        for i, arm in enumerate(self.arms):
            s = arm.read_state()
            if now - s.t_receive > cfg.safety.stale_state_s:
                self.stop("stale_state", f"arm {i} state stale: last received {now - s.t_receive:.3f} s ago "
                          f"(limit {cfg.safety.stale_state_s:g} s)", i)
                raise SafetyStop(self.stop_reason)
            window = self._lat(i, "camera_s") + span + 0.5
            states.append(arm.state_history(window) or [s])
        frames = [cam.recent_frames(cfg.frame_window) for cam in self.cameras]
        t_cap = [np.array([f.t_receive for f in fr]) - self._lat(i, "camera_s") for i, fr in enumerate(frames)]
        t_last = min(float(tc[-1]) for tc in t_cap)  # the newest time every camera has a frame of
        t_ref = t_last - obs_dt * np.arange(cfg.obs_horizon)[::-1]  # (To,)
        robots = []
        for i in range(len(self.arms)):
            idx = np.argmin(np.abs(t_cap[i][None, :] - t_ref[:, None]), axis=1)  # nearest frame: soft sync
            tc = t_cap[i][idx]
            st = states[i]
            ts = np.array([s.t_receive for s in st]) - self._lat(i, "proprio_s")
            T, w = interpolate_states(tc, ts, np.stack([s.T_world_tcp for s in st]),
                                      np.array([s.gripper_width for s in st]))
            robots.append(RobotObs(frames=tuple(frames[i][k] for k in idx), t_capture=tc, T_world_tcp=T,
                                   gripper_width=w))
        return Observation(t=t_last, t_read=now, robots=tuple(robots))

    # --- actions ------------------------------------------------------------------------------------------
    def _check_chunk(self, i: int, T: FloatArray, w: FloatArray, t_effect: FloatArray, state: ArmState
                     ) -> tuple[FloatArray | None, FloatArray | None]:
        """Safety of arm ``i``'s targets: (clamped poses, clamped widths), or None where rejected/stopped."""
        sc = self.config.safety
        if not (np.all(np.isfinite(T)) and np.all(np.isfinite(w))):
            self.stop("non_finite", f"arm {i}: the action chunk holds NaN or inf; nothing sent", i)
            return None, None
        R = T[:, :3, :3]
        orth = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max() if len(R) else 0.0
        if orth > 1e-4 or np.any(np.linalg.det(R) < 0.99) or np.any(np.abs(T[:, 3] - [0, 0, 0, 1]) > 1e-9):
            self.stop("non_finite", f"arm {i}: an action pose is not a rigid transform (|R R^T - I| = {orth:.2g}); "
                      "nothing sent", i)
            return None, None
        lo, hi = np.array(sc.workspace_lo), np.array(sc.workspace_hi)
        p = T[:, :3, 3]
        out = (p < lo) | (p > hi)
        if np.any(out):
            k = int(np.flatnonzero(out.any(axis=1))[0])
            self._event(i, "workspace", "clamped", f"arm {i}: {int(out.any(axis=1).sum())} of {len(T)} targets outside "
                        f"the workspace (first: step {k} at {np.round(p[k], 3).tolist()} m), clamped into "
                        f"[{list(sc.workspace_lo)}, {list(sc.workspace_hi)}]")
            T = T.copy()
            T[:, :3, 3] = np.clip(p, lo, hi)
        w_clip = np.clip(w, 0.0, sc.max_width)
        if np.any(w_clip != w):
            self._event(i, "width", "clamped", f"arm {i}: widths {np.round(w[w_clip != w], 4).tolist()} m clamped "
                        f"into [0, {sc.max_width:g}] m")
        if len(T):
            # speed from the measured pose (at its capture time) to the first target, then step to step
            t_m = state.t_receive - self._lat(i, "proprio_s")
            P = np.concatenate([state.T_world_tcp[None], T])
            tt = np.concatenate([[t_m], t_effect])
            dt = np.maximum(np.diff(tt), 1e-6)
            v = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1) / dt
            om = _rotation_angle(P[1:, :3, :3], P[:-1, :3, :3]) / dt
            for name, val, lim, unit in (("TCP speed", v, sc.max_tcp_speed, "m/s"),
                                         ("TCP rotation speed", om, sc.max_rot_speed, "rad/s")):
                if np.any(val > lim):
                    k = int(np.argmax(val > lim))
                    where = "from the measured pose to the first target" if k == 0 else f"into step {k}"
                    self._event(i, "speed", "rejected", f"arm {i}: {name} {val[k]:.2f} {unit} {where} exceeds "
                                f"{lim:g} {unit}; chunk rejected, nothing sent")
                    return None, None
        return T, w_clip

    def act(self, chunk: ActionChunk, obs: Observation) -> list[SendReport]:
        """Timestamp, check and send ``chunk`` (meant from ``obs.t`` on); returns what went to each arm."""
        cfg = self.config
        n = len(self.arms)
        T_all, w_all = np.asarray(chunk.T_world_tcp, dtype=np.float64), np.asarray(chunk.width, dtype=np.float64)
        if T_all.ndim != 4 or T_all.shape[0] != n or T_all.shape[2:] != (4, 4) or w_all.shape != T_all.shape[:2]:
            raise ValueError(f"action chunk must be ({n}, Ta, 4, 4) poses and ({n}, Ta) widths, got "
                             f"{T_all.shape} and {w_all.shape}")
        dt_exec = cfg.policy_dt / cfg.speed
        t_meant: FloatArray = obs.t + dt_exec * np.arange(T_all.shape[1], dtype=np.float64)  # (Ta,) when each step should take effect
        reports: list[SendReport] = []
        empty = np.zeros(0)
        if n == 2 and self.stop_reason is None:
            gap = np.linalg.norm(T_all[0, :, :3, 3] - T_all[1, :, :3, 3], axis=1)
            if np.any(gap < cfg.safety.min_tcp_distance):
                k = int(np.argmax(gap < cfg.safety.min_tcp_distance))
                reason = (f"arms 0 and 1: the TCPs would come within {gap[k] * 1000:.0f} mm of each other at step {k} "
                          f"(limit {cfg.safety.min_tcp_distance * 1000:.0f} mm); chunk rejected, nothing sent")
                self._event(None, "arm_arm", "rejected", reason)
                return [SendReport(i, empty, empty, 0, 0, rejected=reason) for i in range(n)]
        for i, arm in enumerate(self.arms):
            if self.stop_reason is not None:
                reports.append(SendReport(i, empty, empty, 0, 0, rejected=self.stop_reason))
                continue
            now = self.clock()
            l_arm, l_grip = self._lat(i, "arm_s"), self._lat(i, "gripper_s")
            pose_t, pose_keep = self._keep(i, "pose", t_meant - l_arm, now, dt_exec)
            width_t, width_keep = self._keep(i, "width", t_meant - l_grip, now, dt_exec)
            T, w = self._check_chunk(i, T_all[i][pose_keep], w_all[i][width_keep], pose_t + l_arm, arm.read_state())
            if T is None or w is None:
                reports.append(SendReport(i, empty, empty, 0, 0, rejected=self.events[-1].reason))
                continue
            if len(T):
                arm.schedule_waypoints(T, pose_t)
            if len(w):
                arm.schedule_gripper(w, width_t)
            reports.append(SendReport(i, pose_t, width_t, int(len(t_meant) - pose_keep.sum()),
                                      int(len(t_meant) - width_keep.sum())))
        return reports

    def _keep(self, i: int, what: str, t_send: FloatArray, now: float, dt_exec: float
              ) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Send times still in the future, and the mask of steps kept. When every step is already past, the
        last one is sent one step from now (UMI's fallback), so the arm still gets the chunk's end."""
        keep = t_send > now
        if np.any(keep):
            return t_send[keep], keep
        if len(t_send) == 0:
            return t_send, keep
        self._event(i, "stale_actions", "dropped", f"arm {i}: every {what} step of the chunk was already past "
                    f"(newest {now - t_send[-1]:.3f} s ago); its last step goes out for {dt_exec:.3f} s from now")
        keep[-1] = True
        return np.array([now + dt_exec]), keep

    def step(self, policy: Policy) -> tuple[Observation, list[SendReport]]:
        """One control cycle: observe, infer, send."""
        obs = self.get_obs()
        return obs, self.act(policy(obs), obs)
