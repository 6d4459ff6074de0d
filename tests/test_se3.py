import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from umi_ops import se3


def _random_T(rng: np.random.Generator, n: int) -> np.ndarray:
    return se3.make_T(Rotation.random(n, random_state=int(rng.integers(1 << 30))), rng.normal(size=(n, 3)))


def test_inverse_and_composition_identities() -> None:
    rng = np.random.default_rng(0)
    A, B = _random_T(rng, 5), _random_T(rng, 5)
    np.testing.assert_allclose(A @ se3.inv(A), np.broadcast_to(np.eye(4), A.shape), atol=1e-12)
    np.testing.assert_allclose(se3.inv(A @ B), se3.inv(B) @ se3.inv(A), atol=1e-12)


def test_relative_absolute_round_trip() -> None:
    rng = np.random.default_rng(1)
    T_w_a, T_w_b = _random_T(rng, 4), _random_T(rng, 4)
    T_a_b = se3.inv(T_w_a) @ T_w_b
    np.testing.assert_allclose(T_w_a @ T_a_b, T_w_b, atol=1e-12)


def test_pose7_columns_round_trip_and_scalar_first() -> None:
    rng = np.random.default_rng(2)
    T = _random_T(rng, 6)
    cols = se3.pose_columns("tcp", T)
    assert list(cols) == ["tcp_x", "tcp_y", "tcp_z", "tcp_qw", "tcp_qx", "tcp_qy", "tcp_qz"]
    assert np.all(cols["tcp_qw"] >= 0)
    np.testing.assert_allclose(se3.poses_from_columns("tcp", cols), T, atol=1e-12)
    q = se3.to_pose7(se3.make_T(Rotation.from_euler("z", 90, degrees=True), np.zeros(3)))[3:]
    np.testing.assert_allclose(q, [np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=1e-12)


def test_look_at_is_opencv_camera() -> None:
    T = se3.look_at(np.array([0.0, -1.0, 0.0]), np.zeros(3))
    np.testing.assert_allclose(T[:3, 2], [0, 1, 0], atol=1e-12)  # z forward
    np.testing.assert_allclose(T[:3, 1], [0, 0, -1], atol=1e-12)  # y down
    assert np.isclose(np.linalg.det(T[:3, :3]), 1.0)


def test_unwrap_rotvec_removes_the_flip_at_pi_and_keeps_the_rotation() -> None:
    # a gripper pointing down (about pi about x) tilting through pi while it turns about z: as_rotvec flips
    t = np.linspace(0.0, 1.0, 61)
    rots = Rotation.from_euler("zx", np.stack([0.4 * t, np.pi - 0.3 + 0.6 * t], axis=1))
    raw = rots.as_rotvec()
    assert np.linalg.norm(np.diff(raw, axis=0), axis=1).max() > 5.0  # the flip is there
    un = se3.unwrap_rotvec(raw)
    step = (rots[:-1].inv() * rots[1:]).magnitude()
    assert np.all(np.linalg.norm(np.diff(un, axis=0), axis=1) <= 2.0 * step + 1e-9)
    np.testing.assert_allclose((Rotation.from_rotvec(un).inv() * rots).magnitude(), 0.0, atol=1e-9)
    np.testing.assert_array_equal(un[0], raw[0])
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        se3.unwrap_rotvec(np.zeros(3))
