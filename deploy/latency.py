"""Latency calibration, as UMI's appendix does it, and the latency file the controller reads.

- Arm and gripper: command a sinusoid (TCP along one world axis; gripper width) and record the measured
  signal with its receive times. Cross-correlating command and measurement (Pearson correlation over lags
  on a 1 ms grid, refined by a parabola through the peak) gives the end-to-end latency from command time
  to the controller receiving the measured effect: execution latency plus proprioception latency.
- Proprioception: the median of ``t_receive - t_measured`` where the backend stamps its samples on the
  controller clock; otherwise a value the caller gives (e.g. from the maker's specification), recorded
  as such.
- Execution latency of each actuator = end-to-end minus proprioception.
- Camera: the camera looks at a time display (UMI's rolling QR code; the simulator's frames carry the
  time they show): latency = median of receive time minus displayed time.

The result is a :class:`LatencyCalibration`, written as ``latency.json`` (:meth:`LatencyCalibration.write`)
with how each number was measured. The controller takes its latencies only from such a file.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from deploy.arm import Arm, ArmState, Camera, CameraFrame, FloatArray

LATENCY_KEYS = ("arm_s", "gripper_s", "camera_s", "proprio_s")


@dataclass(frozen=True)
class LatencyCalibration:
    """Measured latencies (seconds) of one robot's actuators and streams, and how each was measured.

    arm_s / gripper_s: execution latency (a command takes effect this long after its time stamp);
    camera_s: capture to receipt of a wrist-camera frame; proprio_s: measurement to receipt of a state.
    method: per latency key, a sentence saying how it was measured; details: the raw figures (end-to-end
    latencies, correlation peaks, sample counts).
    """

    robot: str
    arm_s: float
    gripper_s: float
    camera_s: float
    proprio_s: float
    method: dict[str, str] = field(default_factory=dict)
    details: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for k in LATENCY_KEYS:
            v = getattr(self, k)
            if not (isinstance(v, int | float) and math.isfinite(v) and -0.01 <= v <= 2.0):
                raise ValueError(f"latency {k} must be a finite number of seconds in [-0.01, 2], got {v!r}")

    def write(self, path: str | os.PathLike[str]) -> Path:
        """Write as JSON (atomically: a temp file renamed into place); returns the path."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_suffix(p.suffix + ".tmp")
        tmp.write_text(json.dumps(asdict(self), indent=2, sort_keys=True) + "\n")
        tmp.replace(p)
        return p

    @classmethod
    def read(cls, path: str | os.PathLike[str]) -> LatencyCalibration:
        """Read a latency file written by :meth:`write`; says which keys are missing or unknown."""
        d: dict[str, Any] = json.loads(Path(path).read_text())
        known = {"robot", *LATENCY_KEYS, "method", "details"}
        missing = {"robot", *LATENCY_KEYS} - set(d)
        if missing:
            raise ValueError(f"{path}: latency file lacks {sorted(missing)}; it has {sorted(d)}")
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"{path}: unknown keys {sorted(unknown)} in the latency file")
        return cls(robot=str(d["robot"]), **{k: float(d[k]) for k in LATENCY_KEYS},
                   method=dict(d.get("method", {})), details={k: float(v) for k, v in d.get("details", {}).items()})


def default_latency_path(robot: str, root: str | os.PathLike[str] | None = None) -> Path:
    """``$UMI_DATA/calibration/latency_<robot>.json`` (docs/DESIGN.md section 3's data root)."""
    from umi_ops.artifacts import data_root

    return data_root(root) / "calibration" / f"latency_{robot}.json"


@dataclass(frozen=True)
class CalibrationConfig:
    """The calibration motion and its analysis.

    The TCP moves ``amplitude_m * sin(2 pi frequency_hz t)`` along world axis ``axis`` (0 = x) around its
    start pose, and the gripper width ``width_center_m + width_amplitude_m * sin(2 pi gripper_frequency_hz t)``,
    for ``duration_s`` after a ``lead_s`` wait; the first ``settle_s`` are left out of the analysis.
    Lags are searched in ``[0, max_lag_s]`` (keep it under half a period: a sinusoid's correlation repeats).
    """

    duration_s: float = 6.0
    lead_s: float = 0.3
    settle_s: float = 0.5
    amplitude_m: float = 0.02
    frequency_hz: float = 1.0
    axis: int = 0
    width_center_m: float = 0.04
    width_amplitude_m: float = 0.02
    gripper_frequency_hz: float = 1.0
    command_dt: float = 0.01  # waypoint spacing, s
    poll_s: float = 0.25  # how often the state and frame ring buffers are read, s
    max_lag_s: float = 0.45
    lag_step_s: float = 0.001

    def __post_init__(self) -> None:
        for name in ("duration_s", "amplitude_m", "frequency_hz", "gripper_frequency_hz", "command_dt", "poll_s",
                     "max_lag_s", "lag_step_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        if self.axis not in (0, 1, 2):
            raise ValueError(f"axis must be 0, 1 or 2 (world x, y, z), got {self.axis}")
        if self.max_lag_s >= 0.5 / max(self.frequency_hz, self.gripper_frequency_hz):
            raise ValueError(f"max_lag_s ({self.max_lag_s}) must be under half the sinusoid's period")
        if self.settle_s + self.max_lag_s >= self.duration_s:
            raise ValueError("duration_s must exceed settle_s + max_lag_s")
        if not 0 < self.width_center_m - self.width_amplitude_m:
            raise ValueError("the width sinusoid must stay above 0 m")


def estimate_lag(t_cmd_fn_lags: FloatArray, command: FloatArray, measured: FloatArray) -> tuple[float, float]:
    """The lag maximising the Pearson correlation of ``command[j]`` (L, N: the command at ``t_i - lag_j``)
    with ``measured`` (N,), refined by a parabola through the peak and its neighbours.

    ``t_cmd_fn_lags`` (L,) are the lags, evenly spaced. Returns (lag, peak correlation)."""
    lags = t_cmd_fn_lags
    c = command - command.mean(axis=1, keepdims=True)
    m = measured - measured.mean()
    den = np.linalg.norm(c, axis=1) * np.linalg.norm(m)
    corr = (c @ m) / np.where(den > 0, den, np.inf)
    k = int(np.argmax(corr))
    lag = float(lags[k])
    if 0 < k < len(lags) - 1:
        y0, y1, y2 = corr[k - 1], corr[k], corr[k + 1]
        curv = y0 - 2 * y1 + y2
        if curv < 0:
            lag += float(0.5 * (y0 - y2) / curv) * float(lags[1] - lags[0])
    return lag, float(corr[k])


def _xcorr_latency(t_start: float, t_end: float, f: float, samples_t: FloatArray, samples_y: FloatArray,
                   cfg: CalibrationConfig) -> tuple[float, float]:
    """End-to-end latency of a sinusoid ``sin(2 pi f (t - t_start))`` commanded over ``[t_start, t_end]``,
    from measured samples ``samples_y`` received at ``samples_t``."""
    grid = np.arange(t_start + cfg.settle_s + cfg.max_lag_s, min(t_end, float(samples_t[-1])), cfg.lag_step_s)
    if len(grid) < 10:
        raise ValueError("calibration: too few measured samples inside the analysis window")
    measured = np.interp(grid, samples_t, samples_y)
    lags = np.arange(0.0, cfg.max_lag_s + 0.5 * cfg.lag_step_s, cfg.lag_step_s)
    command = np.sin(2 * np.pi * f * (grid[None, :] - lags[:, None] - t_start))  # (L, N)
    return estimate_lag(lags, command, measured)


def _record(arm: Arm, camera: Camera, until: float, poll_s: float, states: dict[float, ArmState],
            frames: dict[int, CameraFrame]) -> None:
    while arm.clock() < until:
        arm.sleep(poll_s)
        for s in arm.state_history(2 * poll_s + 0.1):
            states[s.t_receive] = s
        for fr in camera.recent_frames(1000):
            frames[fr.frame_idx] = fr


def calibrate_latency(arm: Arm, camera: Camera | None = None, config: CalibrationConfig | None = None,
                      proprio_s: float | None = None) -> LatencyCalibration:
    """Measure ``arm``'s latencies (see the module docstring); the arm must be connected and free to move
    ``amplitude_m`` along the axis. ``camera`` defaults to ``arm`` when it is also a :class:`Camera`.
    ``proprio_s``: the proprioception latency to assume when the arm's states carry no ``t_measured``."""
    cfg = config or CalibrationConfig()
    if camera is None:
        if not isinstance(arm, Camera):
            raise ValueError("calibrate_latency: give the wrist camera (the arm is not a Camera)")
        camera = arm
    s0 = arm.read_state()
    T0 = s0.T_world_tcp
    t_start = arm.clock() + cfg.lead_s
    t_end = t_start + cfg.duration_s
    ts = np.arange(t_start, t_end + 0.5 * cfg.command_dt, cfg.command_dt)
    T = np.repeat(T0[None], len(ts), axis=0)
    T[:, cfg.axis, 3] += cfg.amplitude_m * np.sin(2 * np.pi * cfg.frequency_hz * (ts - t_start))
    w = cfg.width_center_m + cfg.width_amplitude_m * np.sin(2 * np.pi * cfg.gripper_frequency_hz * (ts - t_start))
    arm.schedule_waypoints(np.concatenate([T0[None], T, T0[None]]),
                           np.concatenate([[t_start - 1e-3], ts, [t_end + 0.3]]))
    arm.schedule_gripper(np.concatenate([[cfg.width_center_m], w]), np.concatenate([[t_start - 1e-3], ts]))
    states: dict[float, ArmState] = {}
    frames: dict[int, CameraFrame] = {}
    _record(arm, camera, t_end + cfg.max_lag_s + 0.1, cfg.poll_s, states, frames)
    if arm.stop_reason is not None:
        raise RuntimeError(f"calibration: the arm stopped: {arm.stop_reason}")
    st = sorted(states.values(), key=lambda s: s.t_receive)
    t_rec = np.array([s.t_receive for s in st])
    e2e_arm, c_arm = _xcorr_latency(t_start, t_end, cfg.frequency_hz, t_rec,
                                    np.array([s.T_world_tcp[cfg.axis, 3] for s in st]), cfg)
    e2e_grip, c_grip = _xcorr_latency(t_start, t_end, cfg.gripper_frequency_hz, t_rec,
                                      np.array([s.gripper_width for s in st]), cfg)
    stamped = [s.t_receive - s.t_measured for s in st if s.t_measured is not None]
    method: dict[str, str] = {}
    if stamped:
        proprio = float(np.median(stamped))
        method["proprio_s"] = f"median receive minus robot measurement time over {len(stamped)} states"
    elif proprio_s is not None:
        proprio = float(proprio_s)
        method["proprio_s"] = "given (the backend stamps no measurement time)"
    else:
        raise ValueError("calibrate_latency: the arm's states carry no t_measured; pass proprio_s")
    shown = [f.t_receive - f.displayed_time for f in frames.values() if f.displayed_time is not None]
    if not shown:
        raise ValueError("calibrate_latency: no camera frame showed the time display (displayed_time is None)")
    cam = float(np.median(shown))
    xc = ("cross-correlation of a {f:g} Hz sinusoid command with the measured {what} over "
          f"{cfg.duration_s:g} s, minus proprio_s")
    method["arm_s"] = xc.format(f=cfg.frequency_hz, what=f"TCP {'xyz'[cfg.axis]} ({cfg.amplitude_m * 1000:g} mm amplitude)")
    method["gripper_s"] = xc.format(f=cfg.gripper_frequency_hz,
                                    what=f"gripper width ({cfg.width_amplitude_m * 1000:g} mm amplitude)")
    method["camera_s"] = f"median receive time minus displayed time of the time display over {len(shown)} frames"
    details = {"e2e_arm_s": e2e_arm, "e2e_gripper_s": e2e_grip, "xcorr_peak_arm": c_arm, "xcorr_peak_gripper": c_grip,
               "n_states": float(len(st)), "n_frames": float(len(shown)),
               "camera_p05_s": float(np.percentile(shown, 5)), "camera_p95_s": float(np.percentile(shown, 95))}
    return LatencyCalibration(robot=arm.robot, arm_s=e2e_arm - proprio, gripper_s=e2e_grip - proprio, camera_s=cam,
                              proprio_s=proprio, method=method, details=details)
