"""A consumer MEMS IMU (GoPro-like) sampled along the true camera trajectory.

Specific force and angular rate are computed in the IMU's frame, which has the camera's
axes (OpenCV) and sits at ``p_cam_imu`` in the camera frame (a lever arm); then white
noise, a constant bias plus a bias random walk, and sample-time jitter are added. The
GoPro's int16 quantization through SCAL happens in the MP4 writer, as in a camera.
Default densities are those UMI's ORB-SLAM3 uses for the HERO9 (STACK_NOTES.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
GRAVITY_WORLD = np.array([0.0, 0.0, -9.81])


@dataclass(frozen=True)
class ImuNoise:
    rate_hz: float = 200.0
    gyro_noise: float = 0.0015  # rad/s/sqrt(Hz)
    accel_noise: float = 0.017  # m/s^2/sqrt(Hz)
    gyro_walk: float = 5e-5  # rad/s^2/sqrt(Hz)
    accel_walk: float = 0.0055  # m/s^3/sqrt(Hz)
    gyro_bias_sigma: float = 0.003  # rad/s, turn-on bias
    accel_bias_sigma: float = 0.04  # m/s^2, turn-on bias
    rate_ppm_sigma: float = 80.0  # crystal error of the sample clock
    jitter_s: float = 25e-6  # sample-time jitter (1 sigma)
    p_cam_imu: tuple[float, float, float] = (0.0034, -0.0003, -0.0268)  # IMU position in the camera frame (m)

    def __post_init__(self) -> None:
        if self.rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz}")


@dataclass
class ImuTruth:
    t: FloatArray  # (M,) true sample times, s from the start of the video
    accel_true: FloatArray  # (M,3) specific force, m/s^2, IMU (camera-axes) frame
    gyro_true: FloatArray  # (M,3) rad/s
    accel_meas: FloatArray  # (M,3) with noise and bias
    gyro_meas: FloatArray  # (M,3)
    accel_bias: FloatArray  # (M,3)
    gyro_bias: FloatArray  # (M,3)


def simulate_imu(
    t_dense: FloatArray,
    p_cam: FloatArray,
    R_world_cam: FloatArray,
    t_start: float,
    t_end: float,
    noise: ImuNoise,
    rng: np.random.Generator,
) -> ImuTruth:
    """IMU samples in [t_start, t_end) of the dense camera trajectory, times relative to ``t_start``.

    ``t_dense`` (N,) uniform seconds, ``p_cam`` (N,3) and ``R_world_cam`` (N,3,3) in the world.
    """
    dt = float(t_dense[1] - t_dense[0])
    lever = np.asarray(noise.p_cam_imu)
    p_imu = p_cam + np.einsum("nij,j->ni", R_world_cam, lever)
    acc_world = np.gradient(np.gradient(p_imu, dt, axis=0), dt, axis=0)
    # Body angular rate: log(R_k^T R_{k+1}) / dt, at midpoints, then back onto the grid.
    from scipy.spatial.transform import Rotation

    rel = np.swapaxes(R_world_cam[:-1], 1, 2) @ R_world_cam[1:]
    w_mid = Rotation.from_matrix(rel).as_rotvec() / dt
    t_mid = t_dense[:-1] + dt / 2
    rate = noise.rate_hz * (1 + rng.normal(0, noise.rate_ppm_sigma * 1e-6))
    n = int(np.floor((t_end - t_start) * rate))
    t_rel = np.arange(n) / rate + rng.normal(0, noise.jitter_s, n)
    t_rel = np.clip(np.sort(t_rel), 0, None)
    ts = t_start + t_rel
    acc = np.stack([np.interp(ts, t_dense, acc_world[:, i]) for i in range(3)], axis=1)
    gyro = np.stack([np.interp(ts, t_mid, w_mid[:, i]) for i in range(3)], axis=1)
    # World -> IMU: rotation at each sample (nearest dense sample; 0.5 ms).
    idx = np.clip(np.rint((ts - t_dense[0]) / dt).astype(int), 0, len(t_dense) - 1)
    Rt = np.swapaxes(R_world_cam[idx], 1, 2)
    f_true = np.einsum("nij,nj->ni", Rt, acc - GRAVITY_WORLD)
    sdt = 1.0 / noise.rate_hz
    gb = rng.normal(0, noise.gyro_bias_sigma, 3) + np.cumsum(rng.normal(0, noise.gyro_walk * np.sqrt(sdt), (n, 3)), 0)
    ab = rng.normal(0, noise.accel_bias_sigma, 3) + np.cumsum(
        rng.normal(0, noise.accel_walk * np.sqrt(sdt), (n, 3)), 0
    )
    g_meas = gyro + gb + rng.normal(0, noise.gyro_noise * np.sqrt(noise.rate_hz), (n, 3))
    a_meas = f_true + ab + rng.normal(0, noise.accel_noise * np.sqrt(noise.rate_hz), (n, 3))
    return ImuTruth(
        t=t_rel, accel_true=f_true, gyro_true=gyro, accel_meas=a_meas, gyro_meas=g_meas, accel_bias=ab, gyro_bias=gb
    )
