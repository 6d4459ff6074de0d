"""IMU-to-camera rotation and time offset from board poses and the raw gyroscope.

The camera's angular velocity comes from its orientation relative to a static calibration
board in consecutive frames; the gyroscope measures the same angular velocity in the IMU's
own axes (the GPMF file's stored channel order, before any per-model axis mapping), shifted
in time. With ``t_imu = t_cam + time_offset_s`` and ``w_cam = R_cam_imu @ (w_imu - bias)``:

1. coarse offset: correlation of the angular-speed norms (rotation-invariant) over a grid of
   candidate offsets;
2. rotation: Kabsch (SVD) on the paired rotation vectors at that offset, with the gyroscope
   bias re-estimated in turn;
3. fine offset: a scan of the alignment residual around the coarse offset, then a
   golden-section search.

Pairing is exact in time: two frames a < b (up to 0.25 s apart by default) give the camera's rotation
``log(R_a^T R_b)`` (camera frame), and the gyroscope, integrated into an orientation, gives the
IMU's rotation over the same span shifted by the offset; rotation vectors map exactly under
``R_cam_imu``. Divided by the span they are mean angular rates (rad/s), where the bias enters
linearly.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from umi_ops.artifacts import write_text_atomic
from umi_ops.numeric import golden_section

FloatArray = NDArray[np.float64]

__all__ = ["AlignmentError", "ImuCameraAlignment", "align_imu_camera", "camera_angular_velocity", "write_alignment"]


class AlignmentError(ValueError):
    """Too little data or motion to align the IMU with the camera; the message says which."""


@dataclass(frozen=True)
class ImuCameraAlignment:
    """``w_cam = R_cam_imu @ (w_imu - gyro_bias)`` with ``t_imu = t_cam + time_offset_s``."""

    R_cam_imu: FloatArray  # (3, 3)
    time_offset_s: float
    gyro_bias: FloatArray  # (3,) rad/s, IMU axes
    residual_rad_s: float  # RMS of |w_cam - R (w_imu - b)| over the pairs used (mean rates over each pair)
    n_samples: int  # pairs of board poses used
    n_gyro: int  # gyroscope samples in the span used
    correlation: float  # of the angular-speed norms at the coarse offset
    R_cam_imu_nominal: FloatArray | None = None  # the camera model's documented axis mapping, if known

    @property
    def deviation_deg(self) -> float | None:
        """Angle between the fitted and the nominal rotation (degrees), None without a nominal one."""
        if self.R_cam_imu_nominal is None:
            return None
        rel = self.R_cam_imu_nominal.T @ self.R_cam_imu
        return float(np.degrees(Rotation.from_matrix(rel).magnitude()))

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "R_cam_imu": self.R_cam_imu.tolist(),
            "time_offset_s": self.time_offset_s,
            "time_offset_convention": "t_imu = t_cam + time_offset_s",
            "rotation_convention": "w_cam = R_cam_imu @ (w_imu - gyro_bias); w_imu in the GPMF stored axes",
            "gyro_bias_rad_s": self.gyro_bias.tolist(),
            "residual_rad_s": self.residual_rad_s,
            "n_samples": self.n_samples,
            "n_gyro_samples": self.n_gyro,
            "norm_correlation": self.correlation,
        }
        if self.R_cam_imu_nominal is not None:
            d["R_cam_imu_nominal"] = self.R_cam_imu_nominal.tolist()
            d["deviation_from_nominal_deg"] = self.deviation_deg
        return d


def camera_rotation_pairs(
    t_s: FloatArray, R_cam_board: FloatArray, max_window_s: float = 0.25
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Camera rotations between pairs of poses of a static board at most ``max_window_s`` apart.

    ``t_s`` (K,) sorted frame times, ``R_cam_board`` (K, 3, 3). Returns ``(t_a (M,), t_b (M,),
    rotvec (M, 3))``: the rotation vector (rad, camera frame at ``t_a``) taking the camera from
    ``t_a`` to ``t_b``. Longer windows see more rotation against the same pose noise."""
    t = np.asarray(t_s, dtype=np.float64)
    R = np.asarray(R_cam_board, dtype=np.float64)
    ia: list[NDArray[np.intp]] = []
    ib: list[NDArray[np.intp]] = []
    for s in range(1, len(t)):
        a = np.arange(len(t) - s)
        ok = (t[a + s] - t[a] <= max_window_s) & (t[a + s] > t[a])
        if not ok.any():
            break
        ia.append(a[ok])
        ib.append(a[ok] + s)
    if not ia:
        return np.zeros(0), np.zeros(0), np.zeros((0, 3))
    a_idx, b_idx = np.concatenate(ia), np.concatenate(ib)
    # Camera orientation in the board frame: R_board_cam = R_cam_board^T; body-frame increment
    # R_board_cam_a^T R_board_cam_b = R_cam_board_a R_cam_board_b^T.
    rel = R[a_idx] @ np.swapaxes(R[b_idx], 1, 2)
    return t[a_idx], t[b_idx], np.asarray(Rotation.from_matrix(rel).as_rotvec())


def camera_angular_velocity(
    t_s: FloatArray, R_cam_board: FloatArray, max_gap_s: float = 0.1
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Mean camera angular velocity (M, 3) rad/s between consecutive board poses at most
    ``max_gap_s`` apart, with the intervals' start and end times."""
    t = np.asarray(t_s, dtype=np.float64)
    R = np.asarray(R_cam_board, dtype=np.float64)
    dt = np.diff(t)
    keep = (dt > 0) & (dt <= max_gap_s)
    rel = R[:-1] @ np.swapaxes(R[1:], 1, 2)
    w = Rotation.from_matrix(rel).as_rotvec() / np.where(dt > 0, dt, 1.0)[:, None]
    return t[:-1][keep], t[1:][keep], w[keep]


class _GyroIntegral:
    """The gyroscope integrated into an orientation (piecewise-linear rates, midpoint steps), so
    the IMU's rotation between any two times can be read off."""

    def __init__(self, t_s: FloatArray, w: FloatArray) -> None:
        self.t = np.asarray(t_s, dtype=np.float64)
        self.w = np.asarray(w, dtype=np.float64)
        dt = np.diff(self.t)
        steps = Rotation.from_rotvec(0.5 * (self.w[1:] + self.w[:-1]) * dt[:, None]).as_matrix()
        R = np.empty((len(self.t), 3, 3))
        R[0] = np.eye(3)
        for i in range(len(steps)):
            R[i + 1] = R[i] @ steps[i]
        self.R = R  # (N, 3, 3) R_ref_imu at each sample

    def orientation(self, x: FloatArray) -> FloatArray:
        i = np.clip(np.searchsorted(self.t, x, side="right") - 1, 0, len(self.t) - 2)
        h = x - self.t[i]
        span = self.t[i + 1] - self.t[i]
        w_mid = self.w[i] + (self.w[i + 1] - self.w[i]) * (0.5 * h / span)[:, None]
        return np.asarray(self.R[i] @ Rotation.from_rotvec(w_mid * h[:, None]).as_matrix())

    def relative_rotvec(self, a: FloatArray, b: FloatArray) -> FloatArray:
        """(M, 3) rotation vector of the IMU from time ``a`` to ``b``, IMU frame at ``a``."""
        rel = np.swapaxes(self.orientation(a), 1, 2) @ self.orientation(b)
        return np.asarray(Rotation.from_matrix(rel).as_rotvec())


def _kabsch(a: FloatArray, b: FloatArray) -> FloatArray:
    """Rotation R minimizing sum |a_i - R b_i|^2 (a, b (M, 3))."""
    H = b.T @ a
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    return np.asarray(Vt.T @ np.diag([1.0, 1.0, d]) @ U.T)


def _fit_rotation(w_cam: FloatArray, w_imu: FloatArray, weights: FloatArray) -> tuple[FloatArray, FloatArray, float]:
    """R, bias, weighted RMS residual of ``w_cam ≈ R (w_imu - bias)``; bias and R in turn."""
    bias = np.zeros(3)
    sw = np.sqrt(weights)[:, None]
    R = np.eye(3)
    for _ in range(4):
        R = _kabsch(w_cam * sw, (w_imu - bias) * sw)
        bias = np.average(w_imu - w_cam @ R, axis=0, weights=weights)
    r = w_cam - (w_imu - bias) @ R.T
    rms = float(np.sqrt(np.average(np.sum(r * r, axis=1), weights=weights)))
    return R, bias, rms


def align_imu_camera(
    frame_t_s: FloatArray,
    R_cam_board: FloatArray,
    gyro_t_s: FloatArray,
    gyro_imu: FloatArray,
    max_offset_s: float = 0.3,
    coarse_step_s: float = 0.001,
    refine_window_s: float = 0.04,
    max_window_s: float = 0.25,
    R_cam_imu_nominal: FloatArray | None = None,
    source: str = "<input>",
) -> ImuCameraAlignment:
    """Estimate ``R_cam_imu`` and ``time_offset_s`` (``t_imu = t_cam + offset``).

    ``frame_t_s`` (K,) camera frame times and ``R_cam_board`` (K, 3, 3) board rotations of the
    frames where the board was seen; ``gyro_t_s`` (N,) gyroscope times on the same clock and
    ``gyro_imu`` (N, 3) rad/s in the IMU's own axes. Pairs of frames up to ``max_window_s``
    apart are compared with the gyroscope's rotation over the same span, shifted by the offset
    (rotation vectors map exactly under ``R_cam_imu``; divided by the span they are mean rates,
    so a bias enters linearly). The offset is searched in ``[-max_offset_s, max_offset_s]``
    (angular-speed correlation on a ``coarse_step_s`` grid), then the alignment residual is
    scanned ``refine_window_s`` either side and minimized by golden section. Raises
    :class:`AlignmentError` when there is too little overlap or rotation."""
    ta, tb, rv_cam = camera_rotation_pairs(frame_t_s, R_cam_board, max_window_s)
    gt = np.asarray(gyro_t_s, dtype=np.float64)
    gw = np.asarray(gyro_imu, dtype=np.float64)
    if len(gt) < 10:
        raise AlignmentError(f"{source}: only {len(gt)} gyroscope samples")
    order = np.argsort(gt, kind="stable")
    gyro = _GyroIntegral(gt[order], gw[order])
    # Pairs whose shifted span stays inside the gyroscope's for every candidate offset.
    inside = (ta - max_offset_s >= gyro.t[0]) & (tb + max_offset_s <= gyro.t[-1])
    ta, tb, rv_cam = ta[inside], tb[inside], rv_cam[inside]
    if len(ta) < 20:
        raise AlignmentError(
            f"{source}: only {len(ta)} pairs of nearby board poses inside the gyroscope's span (need 20)"
        )
    span = tb - ta
    w_cam = rv_cam / span[:, None]  # (M, 3) mean rates, camera frame
    speed_cam = np.linalg.norm(w_cam, axis=1)
    if float(np.percentile(speed_cam, 90)) < 0.2:
        raise AlignmentError(
            f"{source}: the camera hardly rotates (90th percentile {np.percentile(speed_cam, 90):.2f} rad/s); "
            "turn the camera about all its axes in front of the board"
        )

    def w_imu_at(off: float) -> FloatArray:
        return gyro.relative_rotvec(ta + off, tb + off) / span[:, None]

    def corr(off: float) -> float:
        return float(np.corrcoef(np.linalg.norm(w_imu_at(off), axis=1), speed_cam)[0, 1])

    grid = np.arange(-max_offset_s, max_offset_s + coarse_step_s / 2, coarse_step_s)
    cs = np.array([corr(float(o)) for o in grid])
    best = int(np.nanargmax(cs))
    coarse = float(grid[best])
    weights = np.ones(len(ta))

    def residual(off: float) -> float:
        return _fit_rotation(w_cam, w_imu_at(off), weights)[2]

    # The norms' correlation peak is broad: scan the alignment residual around it, dropping pose
    # glitches (a bad detection spoils every pair it is in) at the best offset, then refine.
    near = np.arange(-refine_window_s, refine_window_s + coarse_step_s / 2, coarse_step_s) + coarse
    near = near[(near >= -max_offset_s) & (near <= max_offset_s)]
    for _ in range(2):
        res = np.array([residual(float(o)) for o in near])
        k = int(np.argmin(res))
        wi = w_imu_at(float(near[k]))
        R, bias, _ = _fit_rotation(w_cam, wi, weights)
        r = np.linalg.norm(w_cam - (wi - bias) @ R.T, axis=1)
        weights = (r <= max(4.0 * float(np.median(r)), 1e-3)).astype(np.float64)
    res = np.array([residual(float(o)) for o in near])
    k = int(np.argmin(res))
    lo = float(near[max(k - 1, 0)])
    hi = float(near[min(k + 1, len(near) - 1)])
    fine = golden_section(residual, lo, hi, tol=1e-6)
    R, bias, rms = _fit_rotation(w_cam, w_imu_at(fine), weights)
    used = weights > 0
    in_span = (gt >= ta[used].min() + fine) & (gt <= tb[used].max() + fine)
    return ImuCameraAlignment(
        R_cam_imu=R, time_offset_s=fine, gyro_bias=bias, residual_rad_s=rms, n_samples=int(used.sum()),
        n_gyro=int(in_span.sum()), correlation=float(cs[best]),
        R_cam_imu_nominal=None if R_cam_imu_nominal is None else np.asarray(R_cam_imu_nominal, dtype=np.float64),
    )


def write_alignment(alignment: ImuCameraAlignment, out_dir: str | os.PathLike[str],
                    extra: dict[str, Any] | None = None) -> Path:
    """Write ``imu_camera_alignment.json`` into ``out_dir`` (atomically)."""
    d = alignment.to_json()
    if extra:
        d.update(extra)
    return write_text_atomic(Path(out_dir) / "imu_camera_alignment.json", json.dumps(d, indent=2) + "\n")


def align_gopro_video(
    video: str | os.PathLike[str],
    frame_t_s: FloatArray,
    R_cam_board: FloatArray,
    max_offset_s: float = 0.3,
) -> ImuCameraAlignment | None:
    """:func:`align_imu_camera` for a GoPro MP4: its GPMF gyroscope in the stored axes (the
    model's axis mapping bypassed) against the board rotations of its frames. ``frame_t_s`` are
    times since the first frame. None when the file has no GPMF gyroscope."""
    from umi_ops.gopro.reader import GoProError, read_gopro

    try:
        gf = read_gopro(video)
    except GoProError:
        return None
    g = gf.gyro
    if g is None or len(g) < 10:
        return None
    # IMU times count from the first frame on the camera clock (start_t_ns is that frame's time).
    t_s = (g.t_ns - (gf.start_t_ns or 0)).astype(np.float64) / 1e9
    return align_imu_camera(frame_t_s, R_cam_board, t_s, g.xyz_stored, max_offset_s=max_offset_s,
                            R_cam_imu_nominal=g.R_cam_stored, source=str(video))
