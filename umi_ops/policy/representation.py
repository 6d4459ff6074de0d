"""Observation and action vectors of the policy: TCP poses as relative trajectories, rotations as 6D.

Frames (docs/DESIGN.md section 4): ``T_world_tcp`` maps TCP-frame points to the world (table
marker) frame. Robot ``i`` is gripper ``i`` (0 = left, 1 = right). Time: the current step is
``t``; observations cover ``To`` steps ``t - (To-1)*s, ..., t`` and actions ``Ta`` steps
``t, t + s, ..., t + (Ta-1)*s`` (``s`` = down-sampling steps). Actions start at the current
step, as UMI's sampler has them, so a relative action's first pose is the identity.

Per step, per robot ``i`` (``obs_dim`` per step; see :func:`layout`):

- ``robot{i}_eef_pos`` (3), ``robot{i}_eef_rot6d`` (6): ``relative``/``delta``: the pose of
  step ``k`` in the current TCP frame, ``T_tcp(t)^-1 @ T_tcp(k)`` (UMI's ``relative``
  obs_pose_repr); ``absolute``: the world-frame pose ``T_world_tcp(k)``.
- ``robot{i}_gripper_width`` (1), m.
- ``robot{i}_eef_rot6d_wrt_start`` (6, optional): rotation of ``T_start^-1 @ T_tcp(k)``,
  ``T_start`` the episode's first TCP pose (UMI's ``robot0_eef_rot_axis_angle_wrt_start``).
- with several robots, for every other robot ``j``: ``robot{i}_eef_pos_wrt{j}`` (3),
  ``robot{i}_eef_rot6d_wrt{j}`` (6): the pose of robot ``i`` at step ``k`` in robot ``j``'s
  CURRENT TCP frame, ``T_world_tcp_j(t)^-1 @ T_world_tcp_i(k)`` (UMI's ``robot0_eef_pos_wrt1``).

The ``delta`` representation changes the action only; its observation is the relative one.

Action per robot ``i`` (10 values per step, robots concatenated: ``action_dim = 10 * n_robots``):
``robot{i}_action_pos`` (3), ``robot{i}_action_rot6d`` (6), ``robot{i}_action_width`` (1):

- ``relative``: ``T_tcp(t)^-1 @ T_tcp(t+k*s)``, the future pose in the current TCP frame;
- ``delta``: each pose relative to the previous one in the sequence (the first to the current
  pose), as UMI's ``convert_pose_mat_rep(..., 'delta')``: position difference in the world
  frame ``p_k - p_{k-1}`` and world-frame rotation increment ``R_k @ R_{k-1}^T``;
- ``absolute``: ``T_world_tcp(t+k*s)``.

6D rotation: the first two ROWS of the rotation matrix, flattened (``R[:2, :]``), which is
what UMI's ``mat_to_rot6d`` and pytorch3d's ``matrix_to_rotation_6d`` compute. Zhou et al.
(2019) write it as the first two columns; that is the same representation of ``R^T`` and
equally continuous. Back to a matrix by Gram-Schmidt.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
import torch
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from umi_ops import se3

__all__ = [
    "ACTION_DIM_PER_ROBOT",
    "ACTION_REPRS",
    "ActionRepr",
    "Feature",
    "FeatureKind",
    "LowdimLayout",
    "action_errors",
    "actions_from_poses",
    "actions_to_poses",
    "check_repr",
    "layout",
    "mat_to_pose9d",
    "mat_to_rot6d",
    "mat_to_rot6d_torch",
    "obs_lowdim",
    "pose9d_to_mat",
    "pose_to_mat",
    "rot6d_to_mat",
    "rot6d_to_mat_torch",
]

ActionRepr = Literal["relative", "delta", "absolute"]
ACTION_REPRS: tuple[ActionRepr, ...] = get_args(ActionRepr)
FeatureKind = Literal["pos", "rot6d", "width"]
FloatArray = NDArray[np.float64]

ACTION_DIM_PER_ROBOT = 10
_EPS = 1e-12


def check_repr(action_repr: str) -> ActionRepr:
    """``action_repr`` if it is one of :data:`ACTION_REPRS`, else a ValueError naming them."""
    if action_repr not in ACTION_REPRS:
        raise ValueError(f"action representation must be one of {ACTION_REPRS}, got {action_repr!r}")
    return action_repr  # type: ignore[return-value]


# ---------------------------------------------------------------------------------------------- rotations

def mat_to_rot6d(R: FloatArray) -> FloatArray:
    """Rotation matrices (..., 3, 3) -> 6D (..., 6): the first two rows, ``[R[0,:], R[1,:]]``."""
    R = np.asarray(R, dtype=np.float64)
    return R[..., :2, :].reshape(*R.shape[:-2], 6).copy()


def rot6d_to_mat(d6: FloatArray) -> FloatArray:
    """6D (..., 6) -> rotation matrices (..., 3, 3) by Gram-Schmidt; exact inverse of :func:`mat_to_rot6d`
    on rotations, the nearest-by-construction rotation for any other input."""
    d6 = np.asarray(d6, dtype=np.float64)
    a1, a2 = d6[..., :3], d6[..., 3:6]
    b1 = a1 / np.maximum(np.linalg.norm(a1, axis=-1, keepdims=True), _EPS)
    b2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = b2 / np.maximum(np.linalg.norm(b2, axis=-1, keepdims=True), _EPS)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-2)


def mat_to_rot6d_torch(R: torch.Tensor) -> torch.Tensor:
    """Torch :func:`mat_to_rot6d`: (..., 3, 3) -> (..., 6)."""
    return R[..., :2, :].reshape(*R.shape[:-2], 6)


def rot6d_to_mat_torch(d6: torch.Tensor) -> torch.Tensor:
    """Torch :func:`rot6d_to_mat`: (..., 6) -> (..., 3, 3), differentiable."""
    a1, a2 = d6[..., :3], d6[..., 3:6]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    b2 = a2 - (b1 * a2).sum(dim=-1, keepdim=True) * b1
    b2 = b2 / b2.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-2)


# ---------------------------------------------------------------------------------------------- poses

def pose_to_mat(pos: FloatArray, rotvec: FloatArray) -> FloatArray:
    """Positions (..., 3) and rotation vectors (..., 3) (the replay buffer's ``eef_pos`` and
    ``eef_rot_axis_angle``) -> transforms (..., 4, 4)."""
    pos = np.asarray(pos, dtype=np.float64)
    rotvec = np.asarray(rotvec, dtype=np.float64)
    batch = pos.shape[:-1]
    R = Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_matrix().reshape(*batch, 3, 3)
    return se3.make_T(R, pos)


def mat_to_pose9d(T: FloatArray) -> FloatArray:
    """Transforms (..., 4, 4) -> (..., 9): position then 6D rotation."""
    T = np.asarray(T, dtype=np.float64)
    return np.concatenate([T[..., :3, 3], mat_to_rot6d(T[..., :3, :3])], axis=-1)


def pose9d_to_mat(d9: FloatArray) -> FloatArray:
    """(..., 9) position + 6D rotation -> transforms (..., 4, 4)."""
    d9 = np.asarray(d9, dtype=np.float64)
    return se3.make_T(rot6d_to_mat(d9[..., 3:9]), d9[..., :3])


def _relative(T_base: FloatArray, T: FloatArray) -> FloatArray:
    """``T_base^-1 @ T``: T_base (..., 4, 4) broadcast against T (..., K, 4, 4)."""
    return se3.inv(T_base)[..., None, :, :] @ T


# ---------------------------------------------------------------------------------------------- layout

@dataclass(frozen=True)
class Feature:
    """One named piece of a low-dimensional vector: ``vector[..., start:stop]``."""

    name: str
    kind: FeatureKind
    start: int
    stop: int

    @property
    def slice(self) -> slice:
        return slice(self.start, self.stop)


@dataclass(frozen=True)
class LowdimLayout:
    """Where each feature sits in the per-step observation vector (``obs``) and the per-step action
    vector (``action``). ``lowdim`` tensors are (..., To, obs_dim), ``action`` tensors (..., Ta, action_dim)."""

    n_robots: int
    action_repr: ActionRepr
    include_wrt_start: bool
    obs: tuple[Feature, ...]
    action: tuple[Feature, ...]

    @property
    def obs_dim(self) -> int:
        return self.obs[-1].stop

    @property
    def action_dim(self) -> int:
        return self.action[-1].stop

    def slices(self, key: Literal["obs", "action"], kind: FeatureKind) -> list[slice]:
        """The slices of every feature of ``kind`` in the ``obs`` or ``action`` vector."""
        feats = self.obs if key == "obs" else self.action
        return [f.slice for f in feats if f.kind == kind]

    @property
    def obs_rotation_slices(self) -> list[slice]:
        return self.slices("obs", "rot6d")

    @property
    def action_rotation_slices(self) -> list[slice]:
        return self.slices("action", "rot6d")

    def kinds(self, key: Literal["obs", "action"]) -> list[FeatureKind]:
        """Per dimension of the ``obs`` or ``action`` vector its kind."""
        feats = self.obs if key == "obs" else self.action
        return [f.kind for f in feats for _ in range(f.start, f.stop)]


def _features(spec: list[tuple[str, FeatureKind, int]]) -> tuple[Feature, ...]:
    out: list[Feature] = []
    start = 0
    for name, kind, n in spec:
        out.append(Feature(name, kind, start, start + n))
        start += n
    return tuple(out)


def layout(n_robots: int, action_repr: ActionRepr = "relative", include_wrt_start: bool = True) -> LowdimLayout:
    """The observation/action vector layout for ``n_robots`` grippers.

    Per robot the observation has 3 + 6 + 1 (pose, width), + 6 with ``include_wrt_start``, + 9 per
    other robot: 16 for one gripper, 2 x 25 = 50 for two (with ``include_wrt_start``). The action has
    10 per robot. Dimensions do not depend on ``action_repr``; the meaning does (module docstring)."""
    if not isinstance(n_robots, int) or n_robots < 1:
        raise ValueError(f"n_robots must be an int >= 1, got {n_robots!r}")
    check_repr(action_repr)
    obs: list[tuple[str, FeatureKind, int]] = []
    act: list[tuple[str, FeatureKind, int]] = []
    for i in range(n_robots):
        obs += [(f"robot{i}_eef_pos", "pos", 3), (f"robot{i}_eef_rot6d", "rot6d", 6),
                (f"robot{i}_gripper_width", "width", 1)]
        if include_wrt_start:
            obs.append((f"robot{i}_eef_rot6d_wrt_start", "rot6d", 6))
        for j in range(n_robots):
            if j != i:
                obs += [(f"robot{i}_eef_pos_wrt{j}", "pos", 3), (f"robot{i}_eef_rot6d_wrt{j}", "rot6d", 6)]
        act += [(f"robot{i}_action_pos", "pos", 3), (f"robot{i}_action_rot6d", "rot6d", 6),
                (f"robot{i}_action_width", "width", 1)]
    return LowdimLayout(n_robots, action_repr, include_wrt_start, _features(obs), _features(act))


# ---------------------------------------------------------------------------------------------- obs / action

def _check_poses(T: FloatArray, name: str) -> FloatArray:
    T = np.asarray(T, dtype=np.float64)
    if T.ndim < 4 or T.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must be (..., n_robots, steps, 4, 4), got {T.shape}")
    return T


def obs_lowdim(T_world_tcp: FloatArray, width: FloatArray, T_world_start: FloatArray | None,
               action_repr: ActionRepr = "relative") -> FloatArray:
    """Low-dimensional observation (..., To, obs_dim) from the last ``To`` steps (oldest first, current last).

    T_world_tcp: (..., n_robots, To, 4, 4) TCP poses in the world frame; width: (..., n_robots, To)
    m; T_world_start: (..., n_robots, 4, 4) each robot's episode start pose, or None for a layout
    without ``wrt_start``. The layout is ``layout(n_robots, action_repr, T_world_start is not None)``;
    leading dimensions (a batch) are optional."""
    check_repr(action_repr)
    T = _check_poses(T_world_tcp, "T_world_tcp")
    R = T.shape[-4]
    width = np.asarray(width, dtype=np.float64).reshape(*T.shape[:-2])
    T_cur = T[..., -1, :, :]  # (..., R, 4, 4)
    T_s = None if T_world_start is None else np.asarray(T_world_start, dtype=np.float64).reshape(T_cur.shape)
    parts: list[FloatArray] = []
    for i in range(R):
        Ti = T[..., i, :, :, :]  # (..., To, 4, 4)
        own = Ti if action_repr == "absolute" else _relative(T_cur[..., i, :, :], Ti)
        parts += [mat_to_pose9d(own), width[..., i, :, None]]
        if T_s is not None:
            parts.append(mat_to_rot6d(_relative(T_s[..., i, :, :], Ti)[..., :3, :3]))
        for j in range(R):
            if j != i:
                parts.append(mat_to_pose9d(_relative(T_cur[..., j, :, :], Ti)))
    return np.concatenate(parts, axis=-1)


def actions_from_poses(T_world_tcp: FloatArray, width: FloatArray, T_world_current: FloatArray,
                       action_repr: ActionRepr = "relative") -> FloatArray:
    """Action (..., Ta, 10 * n_robots) from future TCP poses.

    T_world_tcp: (..., n_robots, Ta, 4, 4) the poses at ``t, t+s, ...`` in the world frame; width:
    (..., n_robots, Ta) m; T_world_current: (..., n_robots, 4, 4) the current TCP poses (step ``t``)."""
    check_repr(action_repr)
    T = _check_poses(T_world_tcp, "T_world_tcp")
    R = T.shape[-4]
    width = np.asarray(width, dtype=np.float64).reshape(*T.shape[:-2])
    T_cur = np.asarray(T_world_current, dtype=np.float64).reshape(*T.shape[:-3], 4, 4)
    parts: list[FloatArray] = []
    for i in range(R):
        Ti, Tc = T[..., i, :, :, :], T_cur[..., i, :, :]  # (..., Ta, 4, 4), (..., 4, 4)
        if action_repr == "absolute":
            A = Ti
        elif action_repr == "relative":
            A = _relative(Tc, Ti)
        else:
            prev = np.concatenate([Tc[..., None, :, :], Ti[..., :-1, :, :]], axis=-3)  # (..., Ta, 4, 4)
            dR = Ti[..., :3, :3] @ np.swapaxes(prev[..., :3, :3], -1, -2)
            A = se3.make_T(dR, Ti[..., :3, 3] - prev[..., :3, 3])
        parts += [mat_to_pose9d(A), width[..., i, :, None]]
    return np.concatenate(parts, axis=-1)


def actions_to_poses(action: FloatArray, T_world_current: FloatArray,
                     action_repr: ActionRepr = "relative") -> tuple[FloatArray, FloatArray]:
    """Inverse of :func:`actions_from_poses`, for deployment: action (..., Ta, 10 * n_robots) and the
    current TCP poses (..., n_robots, 4, 4) -> world-frame TCP poses (..., n_robots, Ta, 4, 4) and widths
    (..., n_robots, Ta). Rotations pass through Gram-Schmidt, so a predicted (not exactly orthonormal)
    6D becomes a rotation."""
    check_repr(action_repr)
    a = np.asarray(action, dtype=np.float64)
    if a.ndim < 2 or a.shape[-1] % ACTION_DIM_PER_ROBOT:
        raise ValueError(f"action must be (..., Ta, 10 * n_robots), got {a.shape}")
    R = a.shape[-1] // ACTION_DIM_PER_ROBOT
    lead, Ta = a.shape[:-2], a.shape[-2]
    T_cur = np.asarray(T_world_current, dtype=np.float64)
    if T_cur.shape != (*lead, R, 4, 4):
        raise ValueError(f"T_world_current must be {(*lead, R, 4, 4)} for an action of shape {a.shape}, "
                         f"got {T_cur.shape}")
    a = a.reshape(*lead, Ta, R, ACTION_DIM_PER_ROBOT)
    A = pose9d_to_mat(np.moveaxis(a[..., :9], -2, -3))  # (..., R, Ta, 4, 4)
    widths = np.moveaxis(a[..., 9], -1, -2)  # (..., R, Ta)
    if action_repr == "absolute":
        return A, widths
    if action_repr == "relative":
        return T_cur[..., None, :, :] @ A, widths
    pos = T_cur[..., None, :3, 3] + np.cumsum(A[..., :3, 3], axis=-2)
    rot = np.empty(A.shape[:-2] + (3, 3))
    cur = T_cur[..., :3, :3]
    for k in range(Ta):
        cur = A[..., k, :3, :3] @ cur
        rot[..., k, :, :] = cur
    return se3.make_T(rot, pos), widths


def action_errors(pred: torch.Tensor, target: torch.Tensor, n_robots: int) -> dict[str, torch.Tensor]:
    """Mean errors between un-normalized actions (..., Ta, 10 * n_robots), in the action's own frame:
    ``pos_mm`` (Euclidean, mm), ``rot_deg`` (angle of ``R_pred^T R_target``, degrees), ``width_mm``
    (absolute, mm), averaged over every leading dimension, step and robot."""
    if pred.shape != target.shape or pred.shape[-1] != ACTION_DIM_PER_ROBOT * n_robots:
        raise ValueError(f"pred and target must both be (..., {ACTION_DIM_PER_ROBOT * n_robots}), "
                         f"got {tuple(pred.shape)} and {tuple(target.shape)}")
    p = pred.reshape(*pred.shape[:-1], n_robots, ACTION_DIM_PER_ROBOT).double()
    t = target.reshape(*target.shape[:-1], n_robots, ACTION_DIM_PER_ROBOT).double()
    pos = (p[..., :3] - t[..., :3]).norm(dim=-1).mean() * 1000.0
    rel = rot6d_to_mat_torch(p[..., 3:9]).transpose(-1, -2) @ rot6d_to_mat_torch(t[..., 3:9])
    cos = ((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    rot = torch.rad2deg(torch.arccos(cos)).mean()
    width = (p[..., 9] - t[..., 9]).abs().mean() * 1000.0
    return {"pos_mm": pos, "rot_deg": rot, "width_mm": width}
