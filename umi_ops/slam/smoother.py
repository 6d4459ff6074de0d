"""Visual-inertial smoothing of one video (gtsam): every frame gets a pose and a ``state``.

One factor graph per video, solved in batch (Levenberg-Marquardt): per frame a pose, a
velocity and an IMU bias; between consecutive frames a ``CombinedImuFactor`` with the
GoPro's gyroscope and accelerometer preintegrated over the frame interval (bias random walk
included); on every frame with a visual pose a robust (Huber) pose prior. Visual poses that
disagree with the smoothed trajectory by more than ``outlier_sigmas`` are dropped and the
graph is solved again.

States (docs/DESIGN.md section 5, ``trajectories.state``):

- ``tracked``: the frame has an accepted visual pose, or lies between two frames that do and that the front
  end looked at one after the other (it looks at about 15 frames a second, see ``LocalizeOptions.track_fps``);
- ``inertial``: no visual pose, but the frame lies in a gap between tracked frames of at most
  ``max_bridge_s`` seconds, or within ``max_edge_s`` of the first/last tracked frame (the IMU
  carries the pose there);
- ``lost``: everything else (no pose is reported).

The body frame is the camera frame (the IMU samples are stored rotated into it; the few
centimetres of lever arm between IMU and lens are neglected).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from itertools import pairwise

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X
from numpy.typing import NDArray

__all__ = ["ImuNoise", "SmoothOptions", "SmoothResult", "frame_states", "smooth_video"]

FloatArray = NDArray[np.float64]
#: Longest spacing (s) of IMU samples that is integrated across (GoPro IMUs sample at ~200 Hz).
MAX_IMU_GAP_S = 0.05


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time IMU noise densities (UMI's HERO9 figures, ../shared/STACK_NOTES.md)."""

    gyro: float = 0.0015  # rad/s/sqrt(Hz)
    accel: float = 0.017  # m/s^2/sqrt(Hz)
    gyro_walk: float = 5e-5  # rad/s^2/sqrt(Hz)
    accel_walk: float = 0.0055  # m/s^3/sqrt(Hz)


@dataclass(frozen=True)
class SmoothOptions:
    imu: ImuNoise = ImuNoise()
    sigma_rot_rad: float = 0.004  # visual pose prior
    sigma_pos_m: float = 0.002
    huber_k: float = 1.5
    outlier_sigmas: float = 6.0
    max_bridge_s: float = 1.0
    max_edge_s: float = 0.25
    bias_sigma_gyro: float = 0.02
    bias_sigma_accel: float = 0.2


@dataclass(frozen=True)
class SmoothResult:
    T_world_cam: FloatArray  # (N,4,4); NaN where lost
    state: list[str]
    visual_used: NDArray[np.bool_]
    gyro_bias: FloatArray  # (3,) at the middle of the video
    accel_bias: FloatArray


def frame_states(t_s: FloatArray, tracked: NDArray[np.bool_], max_bridge_s: float, max_edge_s: float,
                 looked_at: NDArray[np.bool_] | None = None) -> list[str]:
    """``tracked`` / ``inertial`` / ``lost`` per frame from which frames have visual poses.

    ``looked_at``: the frames the visual front end was given (None: all). A frame it was not given (at high frame
    rates it looks at every k-th) is ``tracked`` when the looked-at frames just before and after it both are."""
    n = len(t_s)
    out = ["lost"] * n
    idx = np.flatnonzero(tracked)
    if not len(idx):
        return out
    for i in idx:
        out[int(i)] = "tracked"
    for a, b in pairwise(idx.tolist()):
        if b - a > 1 and t_s[b] - t_s[a] <= max_bridge_s:
            for k in range(a + 1, b):
                out[k] = "inertial"
    for k in range(idx[0]):
        if t_s[idx[0]] - t_s[k] <= max_edge_s:
            out[k] = "inertial"
    for k in range(idx[-1] + 1, n):
        if t_s[k] - t_s[idx[-1]] <= max_edge_s:
            out[k] = "inertial"
    if looked_at is not None:
        seen = np.flatnonzero(looked_at)
        for a, b in pairwise(seen.tolist()):
            if tracked[a] and tracked[b]:
                for k in range(a + 1, b):
                    out[k] = "tracked"
    return out


def _params(gravity_world: FloatArray, noise: ImuNoise) -> gtsam.PreintegrationCombinedParams:
    p = gtsam.PreintegrationCombinedParams(np.asarray(gravity_world, dtype=np.float64))
    p.setGyroscopeCovariance(np.eye(3) * noise.gyro**2)
    p.setAccelerometerCovariance(np.eye(3) * noise.accel**2)
    p.setIntegrationCovariance(np.eye(3) * 1e-8)
    p.setBiasOmegaCovariance(np.eye(3) * noise.gyro_walk**2)
    p.setBiasAccCovariance(np.eye(3) * noise.accel_walk**2)
    return p


def _interp_pose(Ta: FloatArray, Tb: FloatArray, w: float) -> FloatArray:
    a, b = gtsam.Pose3(Ta), gtsam.Pose3(Tb)
    return np.asarray(a.compose(gtsam.Pose3.Expmap(gtsam.Pose3.Logmap(a.between(b)) * w)).matrix())


def _initial_poses(t: FloatArray, vis: Sequence[FloatArray | None]) -> FloatArray:
    idx = [i for i, T in enumerate(vis) if T is not None]
    out = np.zeros((len(t), 4, 4))
    for k in range(len(t)):
        if vis[k] is not None:
            out[k] = vis[k]
            continue
        before = [i for i in idx if i < k]
        after = [i for i in idx if i > k]
        if before and after:
            a, b = before[-1], after[0]
            out[k] = _interp_pose(vis[a], vis[b], (t[k] - t[a]) / (t[b] - t[a]))  # type: ignore[arg-type]
        else:
            out[k] = vis[before[-1] if before else after[0]]  # type: ignore[assignment]
    return out


def smooth_video(
    t_ns: NDArray[np.int64],
    visual: Sequence[FloatArray | None],
    imu_t_ns: NDArray[np.int64],
    accel: FloatArray,
    gyro: FloatArray,
    gravity_world: FloatArray,
    opts: SmoothOptions | None = None,
    looked_at: NDArray[np.bool_] | None = None,
) -> SmoothResult:
    """Smoothed camera poses at the frame times ``t_ns`` (camera clock, int ns).

    ``visual``: per frame a 4x4 ``T_world_cam`` or None. ``imu_t_ns`` (M,), ``accel`` (M,3) m/s²,
    ``gyro`` (M,3) rad/s in the camera frame, on the same clock. ``looked_at``: the frames the visual front end
    was given (None: all; see :func:`frame_states`): the IMU carries the pose across the others."""
    opts = opts or SmoothOptions()
    n = len(t_ns)
    if len(visual) != n:
        raise ValueError(f"{len(visual)} visual poses for {n} frames")
    tracked = np.array([T is not None for T in visual], dtype=bool)
    if not tracked.any():
        return SmoothResult(np.full((n, 4, 4), np.nan), ["lost"] * n, tracked, np.zeros(3), np.zeros(3))
    t0 = int(t_ns[0])
    t = ((np.asarray(t_ns, dtype=np.int64) - t0) * 1e-9).astype(np.float64)
    ti = ((np.asarray(imu_t_ns, dtype=np.int64) - t0) * 1e-9).astype(np.float64)
    params = _params(gravity_world, opts.imu)
    init = _initial_poses(t, visual)

    pims: list[gtsam.PreintegratedCombinedMeasurements | None] = [None]
    for k in range(1, n):
        pims.append(_preintegrate(params, t[k - 1], t[k], ti, accel, gyro))

    used = tracked.copy()
    result = None
    for _ in range(2):
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        pose_noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(opts.huber_k),
            gtsam.noiseModel.Diagonal.Sigmas(np.array([opts.sigma_rot_rad] * 3 + [opts.sigma_pos_m] * 3)),
        )
        bias_prior = gtsam.noiseModel.Diagonal.Sigmas(
            np.array([opts.bias_sigma_accel] * 3 + [opts.bias_sigma_gyro] * 3))
        graph.add(gtsam.PriorFactorConstantBias(B(0), gtsam.imuBias.ConstantBias(), bias_prior))
        for k in range(n):
            values.insert(X(k), gtsam.Pose3(init[k]) if result is None else result.atPose3(X(k)))
            if result is None:
                dt = t[min(k + 1, n - 1)] - t[max(k - 1, 0)]
                v0 = (init[min(k + 1, n - 1)][:3, 3] - init[max(k - 1, 0)][:3, 3]) / max(dt, 1e-6)
                values.insert(V(k), v0)
                values.insert(B(k), gtsam.imuBias.ConstantBias())
            else:
                values.insert(V(k), result.atVector(V(k)))
                values.insert(B(k), result.atConstantBias(B(k)))
            vk = visual[k]
            if used[k] and vk is not None:
                graph.add(gtsam.PriorFactorPose3(X(k), gtsam.Pose3(vk), pose_noise))
            pim = pims[k]
            if k > 0 and pim is not None:
                graph.add(gtsam.CombinedImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), pim))
            elif k > 0:  # no IMU samples between these frames: hold the state
                graph.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), gtsam.Pose3(),
                                                   gtsam.noiseModel.Isotropic.Sigma(6, 1.0)))
                graph.add(gtsam.BetweenFactorVector(V(k - 1), V(k), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 1.0)))
                graph.add(gtsam.BetweenFactorConstantBias(B(k - 1), B(k), gtsam.imuBias.ConstantBias(),
                                                          gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
        lm = gtsam.LevenbergMarquardtParams()
        lm.setMaxIterations(50)
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, lm).optimize()
        # Drop visual poses the IMU disagrees with, then solve once more.
        bad = []
        for k in (int(i) for i in np.flatnonzero(used)):
            vk = visual[k]
            assert vk is not None
            d = gtsam.Pose3(vk).between(result.atPose3(X(k)))
            r = np.abs(gtsam.Pose3.Logmap(d)) / np.array([opts.sigma_rot_rad] * 3 + [opts.sigma_pos_m] * 3)
            if r.max() > opts.outlier_sigmas:
                bad.append(k)
        if not bad:
            break
        used[bad] = False
    assert result is not None
    states = frame_states(t, used, opts.max_bridge_s, opts.max_edge_s, looked_at)
    T = np.array([result.atPose3(X(k)).matrix() for k in range(n)])
    T[np.array([s == "lost" for s in states])] = np.nan
    mid = result.atConstantBias(B(n // 2))
    return SmoothResult(T, states, used, np.asarray(mid.gyroscope()), np.asarray(mid.accelerometer()))


def _preintegrate(
    params: gtsam.PreintegrationCombinedParams, ta: float, tb: float, ti: FloatArray, accel: FloatArray, gyro: FloatArray
) -> gtsam.PreintegratedCombinedMeasurements | None:
    """Preintegrated IMU between frame times ``ta`` and ``tb`` (zero-order hold, split at the ends).

    None where the samples do not cover the interval, or leave a hole longer than :data:`MAX_IMU_GAP_S`
    in it (a corrupted telemetry payload skipped by the reader): holding one sample over a hole
    integrates a made-up motion that then outvotes the good visual poses there."""
    if tb <= ta or len(ti) < 2 or ta < ti[0] or tb > ti[-1]:
        return None
    i0 = max(int(np.searchsorted(ti, ta, side="right")) - 1, 0)
    i1 = int(np.searchsorted(ti, tb, side="left"))
    if i1 > i0 and float(np.max(np.diff(ti[i0:i1 + 1]))) > MAX_IMU_GAP_S:
        return None
    pim = gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias())
    cur = ta
    for i in range(i0, min(i1, len(ti) - 1) + 1):
        nxt = min(ti[i + 1] if i + 1 < len(ti) else tb, tb)
        dt = nxt - cur
        if dt > 0:
            pim.integrateMeasurement(accel[i], gyro[i], dt)
            cur = nxt
        if cur >= tb:
            break
    return pim if pim.deltaTij() > 0 else None
