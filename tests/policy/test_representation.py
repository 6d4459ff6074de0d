"""Observation/action representation: 6D rotations, relative/delta/absolute round trips, frames of each term."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from umi_ops import se3
from umi_ops.policy.representation import (
    ACTION_REPRS,
    action_errors,
    actions_from_poses,
    actions_to_poses,
    layout,
    mat_to_pose9d,
    mat_to_rot6d,
    mat_to_rot6d_torch,
    obs_lowdim,
    pose9d_to_mat,
    pose_to_mat,
    rot6d_to_mat,
    rot6d_to_mat_torch,
)

IDENTITY_6D = np.array([1.0, 0, 0, 0, 1, 0])


def random_poses(rng: np.random.Generator, *shape: int) -> np.ndarray:
    return pose_to_mat(rng.normal(scale=0.5, size=(*shape, 3)), rng.normal(size=(*shape, 3)))


def test_rot6d_is_first_two_rows_and_round_trips() -> None:
    R = Rotation.random(50, random_state=0).as_matrix()
    d6 = mat_to_rot6d(R)
    assert d6.shape == (50, 6)
    np.testing.assert_array_equal(d6[:, :3], R[:, 0, :])
    np.testing.assert_array_equal(d6[:, 3:], R[:, 1, :])
    np.testing.assert_allclose(rot6d_to_mat(d6), R, atol=1e-12)
    np.testing.assert_allclose(mat_to_rot6d(np.eye(3)), IDENTITY_6D)


def test_rot6d_to_mat_orthonormalizes_any_input() -> None:
    d6 = np.random.default_rng(1).normal(size=(100, 6))
    R = rot6d_to_mat(d6)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    # Gram-Schmidt keeps the first row's direction
    np.testing.assert_allclose(R[:, 0], d6[:, :3] / np.linalg.norm(d6[:, :3], axis=1, keepdims=True), atol=1e-12)


def test_torch_rot6d_matches_numpy() -> None:
    d6 = np.random.default_rng(2).normal(size=(4, 7, 6))
    Rt = rot6d_to_mat_torch(torch.from_numpy(d6))
    np.testing.assert_allclose(Rt.numpy(), rot6d_to_mat(d6), atol=1e-12)
    np.testing.assert_allclose(mat_to_rot6d_torch(Rt).numpy(), mat_to_rot6d(rot6d_to_mat(d6)), atol=1e-12)
    x = torch.from_numpy(d6).requires_grad_()
    rot6d_to_mat_torch(x).sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()


def test_pose9d_round_trip() -> None:
    T = random_poses(np.random.default_rng(3), 20)
    np.testing.assert_allclose(pose9d_to_mat(mat_to_pose9d(T)), T, atol=1e-12)


@pytest.mark.parametrize("n_robots", [1, 2])
@pytest.mark.parametrize("action_repr", ACTION_REPRS)
def test_actions_round_trip(n_robots: int, action_repr: str) -> None:
    rng = np.random.default_rng(4)
    Ta = 16
    T = random_poses(rng, n_robots, Ta)
    w = rng.uniform(0, 0.08, size=(n_robots, Ta))
    cur = random_poses(rng, n_robots)
    a = actions_from_poses(T, w, cur, action_repr)  # type: ignore[arg-type]
    assert a.shape == (Ta, 10 * n_robots)
    assert layout(n_robots).action_dim == a.shape[1]
    P, W = actions_to_poses(a, cur, action_repr)  # type: ignore[arg-type]
    assert P.shape == (n_robots, Ta, 4, 4) and W.shape == (n_robots, Ta)
    np.testing.assert_allclose(P, T, atol=1e-10)
    np.testing.assert_allclose(W, w, atol=0)
    # batched (leading dims) gives the same per item
    Tb = np.stack([T, random_poses(rng, n_robots, Ta)])
    wb = np.stack([w, w])
    cb = np.stack([cur, random_poses(rng, n_robots)])
    ab = actions_from_poses(Tb, wb, cb, action_repr)  # type: ignore[arg-type]
    np.testing.assert_allclose(ab[0], a, atol=1e-12)
    Pb, _ = actions_to_poses(ab, cb, action_repr)  # type: ignore[arg-type]
    np.testing.assert_allclose(Pb, Tb, atol=1e-10)


def test_relative_action_shows_a_known_translation_in_the_tcp_frame() -> None:
    R_cur = Rotation.from_euler("xyz", [0.3, -0.2, 1.1]).as_matrix()
    p_cur = np.array([0.4, -0.1, 0.25])
    cur = se3.make_T(R_cur, p_cur)
    d_world = np.array([0.0, 0.05, -0.02])
    steps = np.arange(4)[:, None] * d_world
    T = se3.make_T(np.broadcast_to(R_cur, (4, 3, 3)), p_cur + steps)[None]
    w = np.full((1, 4), 0.03)
    rel = actions_from_poses(T, w, cur[None], "relative")
    np.testing.assert_allclose(rel[:, :3], steps @ R_cur, atol=1e-12)  # R_cur^T d, per step
    np.testing.assert_allclose(rel[:, 3:9], np.tile(IDENTITY_6D, (4, 1)), atol=1e-12)
    np.testing.assert_allclose(rel[0, :9], np.r_[0, 0, 0, IDENTITY_6D], atol=1e-12)  # actions start at t
    np.testing.assert_allclose(rel[:, 9], 0.03)
    delta = actions_from_poses(T, w, cur[None], "delta")
    np.testing.assert_allclose(delta[0, :3], 0, atol=1e-12)
    np.testing.assert_allclose(delta[1:, :3], np.tile(d_world, (3, 1)), atol=1e-12)  # world-frame differences
    absolute = actions_from_poses(T, w, cur[None], "absolute")
    np.testing.assert_allclose(absolute[:, :3], p_cur + steps, atol=1e-12)
    np.testing.assert_allclose(absolute[:, 3:9], np.tile(mat_to_rot6d(R_cur), (4, 1)), atol=1e-12)


def test_delta_rotation_is_the_world_frame_increment() -> None:
    R0 = Rotation.from_euler("z", 0.2)
    step = Rotation.from_euler("x", 0.1)
    Rs = [step * R0, step * step * R0]
    T = se3.make_T(np.stack([r.as_matrix() for r in Rs]), np.zeros((2, 3)))[None]
    cur = se3.make_T(R0.as_matrix(), np.zeros(3))[None]
    d = actions_from_poses(T, np.zeros((1, 2)), cur, "delta")
    np.testing.assert_allclose(rot6d_to_mat(d[:, 3:9]), np.stack([step.as_matrix()] * 2), atol=1e-12)


@pytest.mark.parametrize("n_robots", [1, 2])
def test_obs_of_a_constant_trajectory_is_identity(n_robots: int) -> None:
    rng = np.random.default_rng(5)
    To = 3
    T_each = random_poses(rng, n_robots)  # (R, 4, 4)
    T = np.repeat(T_each[:, None], To, axis=1)
    w = np.full((n_robots, To), 0.05)
    lay = layout(n_robots)
    obs = obs_lowdim(T, w, T_each, "relative")
    assert obs.shape == (To, lay.obs_dim)
    feats = {f.name: f.slice for f in lay.obs}
    for i in range(n_robots):
        np.testing.assert_allclose(obs[:, feats[f"robot{i}_eef_pos"]], 0, atol=1e-12)
        np.testing.assert_allclose(obs[:, feats[f"robot{i}_eef_rot6d"]], np.tile(IDENTITY_6D, (To, 1)), atol=1e-12)
        np.testing.assert_allclose(obs[:, feats[f"robot{i}_eef_rot6d_wrt_start"]], np.tile(IDENTITY_6D, (To, 1)),
                                   atol=1e-12)
        np.testing.assert_allclose(obs[:, feats[f"robot{i}_gripper_width"]], 0.05)
    # delta keeps the relative observation
    np.testing.assert_array_equal(obs_lowdim(T, w, T_each, "delta"), obs)


def test_obs_terms_frames() -> None:
    """Each term against its definition: own pose in the current TCP frame, pose relative to the start,
    pose of robot i in robot j's current TCP frame; absolute is the world pose."""
    rng = np.random.default_rng(6)
    To = 2
    T = random_poses(rng, 2, To)
    w = rng.uniform(size=(2, To))
    start = random_poses(rng, 2)
    lay = layout(2)
    feats = {f.name: f.slice for f in lay.obs}
    obs = obs_lowdim(T, w, start, "relative")
    absolute = obs_lowdim(T, w, start, "absolute")
    for i, j in ((0, 1), (1, 0)):
        for k in range(To):
            own = np.linalg.inv(T[i, -1]) @ T[i, k]
            np.testing.assert_allclose(obs[k, feats[f"robot{i}_eef_pos"]], own[:3, 3], atol=1e-12)
            np.testing.assert_allclose(obs[k, feats[f"robot{i}_eef_rot6d"]], own[:2, :3].ravel(), atol=1e-12)
            st = np.linalg.inv(start[i]) @ T[i, k]
            np.testing.assert_allclose(obs[k, feats[f"robot{i}_eef_rot6d_wrt_start"]], st[:2, :3].ravel(), atol=1e-12)
            other = np.linalg.inv(T[j, -1]) @ T[i, k]
            np.testing.assert_allclose(obs[k, feats[f"robot{i}_eef_pos_wrt{j}"]], other[:3, 3], atol=1e-12)
            np.testing.assert_allclose(obs[k, feats[f"robot{i}_eef_rot6d_wrt{j}"]], other[:2, :3].ravel(), atol=1e-12)
            np.testing.assert_allclose(absolute[k, feats[f"robot{i}_eef_pos"]], T[i, k, :3, 3], atol=1e-12)
            np.testing.assert_allclose(absolute[k, feats[f"robot{i}_eef_rot6d"]], T[i, k, :2, :3].ravel(), atol=1e-12)
            # the terms that do not depend on the representation
            for name in (f"robot{i}_eef_rot6d_wrt_start", f"robot{i}_eef_pos_wrt{j}", f"robot{i}_gripper_width"):
                np.testing.assert_array_equal(absolute[k, feats[name]], obs[k, feats[name]])
    assert obs_lowdim(T, w, None, "relative").shape == (To, layout(2, include_wrt_start=False).obs_dim)


def test_layout_sizes_and_rotation_slices() -> None:
    one, two = layout(1), layout(2, "delta")
    assert (one.obs_dim, one.action_dim) == (16, 10)
    assert (two.obs_dim, two.action_dim) == (50, 20)
    assert layout(1, include_wrt_start=False).obs_dim == 10
    assert layout(2, include_wrt_start=False).obs_dim == 38
    assert one.action_rotation_slices == [slice(3, 9)]
    assert two.action_rotation_slices == [slice(3, 9), slice(13, 19)]
    assert one.obs_rotation_slices == [slice(3, 9), slice(10, 16)]
    assert one.kinds("action") == ["pos"] * 3 + ["rot6d"] * 6 + ["width"]
    assert len(two.kinds("obs")) == 50 and two.kinds("obs").count("rot6d") == 2 * (6 + 6 + 6)
    with pytest.raises(ValueError, match="action representation"):
        layout(1, "velocity")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="n_robots"):
        layout(0)


def test_action_errors_in_mm_and_degrees() -> None:
    rng = np.random.default_rng(7)
    T = random_poses(rng, 2, 5)
    cur = random_poses(rng, 2)
    w = rng.uniform(size=(2, 5))
    a = actions_from_poses(T, w, cur, "relative")
    off = se3.make_T(Rotation.from_euler("z", 10, degrees=True).as_matrix(), np.array([0.003, 0.004, 0.0]))
    a2 = actions_from_poses(T @ off, w + 0.002, cur, "relative")
    err = action_errors(torch.from_numpy(a2), torch.from_numpy(a), n_robots=2)
    assert float(err["pos_mm"]) == pytest.approx(5.0, abs=1e-6)
    assert float(err["rot_deg"]) == pytest.approx(10.0, abs=1e-5)
    assert float(err["width_mm"]) == pytest.approx(2.0, abs=1e-9)
    zero = action_errors(torch.from_numpy(a), torch.from_numpy(a), n_robots=2)
    assert float(zero["pos_mm"]) == 0.0 and float(zero["rot_deg"]) < 1e-4


def test_bad_shapes_are_refused() -> None:
    with pytest.raises(ValueError, match="10 \\* n_robots"):
        actions_to_poses(np.zeros((16, 11)), np.eye(4)[None], "relative")
    with pytest.raises(ValueError, match="T_world_current"):
        actions_to_poses(np.zeros((16, 20)), np.eye(4)[None], "relative")
    with pytest.raises(ValueError, match="n_robots, steps, 4, 4"):
        obs_lowdim(np.zeros((2, 4, 4)), np.zeros(2), None)
