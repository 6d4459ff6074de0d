"""SE(3) helpers: 4x4 homogeneous transforms, quaternions (scalar first), pose columns.

Convention (docs/DESIGN.md section 4): ``T_a_b`` maps points in frame ``b`` to frame ``a``.
Rotations go through :mod:`scipy.spatial.transform`; nothing here is hand-rolled
beyond composing 4x4 matrices.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

FloatArray = NDArray[np.float64]

POSE_SUFFIXES = ("x", "y", "z", "qw", "qx", "qy", "qz")


def make_T(R: FloatArray | Rotation, p: FloatArray) -> FloatArray:
    """Build 4x4 transform(s) from rotation(s) ``R`` (3x3, (N,3,3) or a Rotation) and ``p`` ((3,) or (N,3))."""
    Rm = R.as_matrix() if isinstance(R, Rotation) else np.asarray(R, dtype=np.float64)
    p = np.asarray(p, dtype=np.float64)
    batch = Rm.shape[:-2]
    T = np.zeros((*batch, 4, 4))
    T[..., :3, :3] = Rm
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def inv(T: FloatArray) -> FloatArray:
    """Inverse of transform(s) ``T`` ((4,4) or (N,4,4))."""
    R = T[..., :3, :3]
    p = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_T(Rt, -np.einsum("...ij,...j->...i", Rt, p))


def transform_points(T: FloatArray, pts: FloatArray) -> FloatArray:
    """Apply ``T`` (4,4) to points (N,3) -> (N,3)."""
    return np.asarray(pts) @ T[:3, :3].T + T[:3, 3]


def translation(x: float, y: float, z: float) -> FloatArray:
    return make_T(np.eye(3), np.array([x, y, z], dtype=np.float64))


def to_pose7(T: FloatArray) -> FloatArray:
    """(…,4,4) -> (…,7) as ``x, y, z, qw, qx, qy, qz`` (unit quaternion, scalar first, qw >= 0).

    A transform with a non-finite rotation (NaN for "no pose") gives NaN throughout."""
    T = np.asarray(T, dtype=np.float64)
    flat = T.reshape(-1, 4, 4)
    ok = np.asarray(np.isfinite(flat[:, :3, :3]).all(axis=(1, 2)), dtype=bool)
    q = np.full((len(flat), 4), np.nan)
    if ok.any():
        q[ok] = Rotation.from_matrix(flat[ok, :3, :3]).as_quat(scalar_first=True)
    q = np.where(q[:, :1] < 0, -q, q)
    out = np.concatenate([np.where(ok[:, None], flat[:, :3, 3], np.nan), q], axis=1)
    return out.reshape(*T.shape[:-2], 7)


def from_pose7(pose: FloatArray) -> FloatArray:
    """(…,7) ``x, y, z, qw, qx, qy, qz`` -> (…,4,4)."""
    pose = np.asarray(pose, dtype=np.float64)
    flat = pose.reshape(-1, 7)
    R = Rotation.from_quat(flat[:, 3:], scalar_first=True).as_matrix()
    return make_T(R, flat[:, :3]).reshape(*pose.shape[:-1], 4, 4)


def pose_column_names(prefix: str) -> list[str]:
    """``["<prefix>_x", ..., "<prefix>_qz"]`` as in docs/DESIGN.md section 4."""
    return [f"{prefix}_{s}" for s in POSE_SUFFIXES]


def pose_columns(prefix: str, T: FloatArray) -> dict[str, FloatArray]:
    """Transforms (N,4,4) -> the seven Parquet columns of docs/DESIGN.md section 4."""
    p7 = to_pose7(T).reshape(-1, 7)
    return {name: p7[:, i] for i, name in enumerate(pose_column_names(prefix))}


def poses_from_columns(prefix: str, columns: dict[str, FloatArray]) -> FloatArray:
    """Inverse of :func:`pose_columns`: seven columns -> (N,4,4)."""
    p7 = np.stack([np.asarray(columns[n], dtype=np.float64) for n in pose_column_names(prefix)], axis=-1)
    return from_pose7(p7)


def rotation_angle(R_a: FloatArray, R_b: FloatArray) -> FloatArray:
    """Angle (rad) of ``R_a^T R_b`` for rotation matrices (…,3,3)."""
    rel = np.swapaxes(R_a, -1, -2) @ R_b
    return np.asarray(Rotation.from_matrix(rel.reshape(-1, 3, 3)).magnitude()).reshape(rel.shape[:-2])


def unwrap_rotvec(rotvec: FloatArray) -> FloatArray:
    """A sequence of rotation vectors (N, 3) made continuous: each one replaced by the equivalent vector
    ``axis * (angle + 2 pi m)`` (the same rotation) nearest to its (already unwrapped) predecessor.

    ``as_rotvec`` keeps angles in [0, pi]; a rotation that passes through pi flips its vector to the
    other side (a jump of about 2 pi in length) while the rotation itself changes little. Unwrapped,
    consecutive vectors differ by about the true rotation between them; lengths may exceed pi."""
    rv = np.array(rotvec, dtype=np.float64, copy=True)
    if rv.ndim != 2 or rv.shape[1] != 3:
        raise ValueError(f"rotvec must be (N, 3), got {rv.shape}")
    m = np.arange(-2, 3, dtype=np.float64)[:, None]  # wraps of 2 pi to try
    for k in range(1, len(rv)):
        prev, cur = rv[k - 1], rv[k]
        theta = float(np.linalg.norm(cur))
        if theta > 1e-9:
            axis = cur / theta
        else:  # identity: any axis; the predecessor's keeps it continuous
            n_prev = float(np.linalg.norm(prev))
            axis = prev / n_prev if n_prev > 1e-9 else np.array([1.0, 0.0, 0.0])
        cand = axis[None, :] * (theta + 2.0 * np.pi * m)
        rv[k] = cand[int(np.argmin(np.linalg.norm(cand - prev[None, :], axis=1)))]
    return rv


_WORLD_UP = np.array([0.0, 0.0, 1.0])


def look_at(eye: FloatArray, target: FloatArray, up: FloatArray = _WORLD_UP) -> FloatArray:
    """``T_world_cam`` of an OpenCV camera (z forward, y down) at ``eye`` looking at ``target``."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError(f"look_at: view direction {z} is parallel to up {up}")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_T(np.stack([x, y, z], axis=1), eye)
