"""SLAM pieces on synthetic data: states, the UMI CSV layout, the inertial smoother."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path
from types import SimpleNamespace

import av
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from umi_ops import se3
from umi_ops.camera.fisheye import FisheyeIntrinsics
from umi_ops.slam.features import frame_stride, iter_frames
from umi_ops.slam.localize import LocalizeOptions, _Solver
from umi_ops.slam.smoother import frame_states, smooth_video
from umi_ops.slam.stage import umi_camera_trajectory_csv


def test_frame_states_bridge_short_gaps_only() -> None:
    t = np.arange(100) / 30.0
    tracked = np.ones(100, dtype=bool)
    tracked[:5] = False  # 0.17 s before the first tracked frame: bridged
    tracked[20:29] = False  # 0.3 s gap: bridged
    tracked[40:90] = False  # 1.7 s gap: lost
    tracked[95:] = False  # 0.17 s after the last: bridged
    s = frame_states(t, tracked, max_bridge_s=1.0, max_edge_s=0.25)
    assert s[:5] == ["inertial"] * 5
    assert s[20:29] == ["inertial"] * 9
    assert s[40:90] == ["lost"] * 50
    assert s[95:] == ["inertial"] * 5
    assert s[10] == "tracked"
    assert frame_states(t, np.zeros(100, dtype=bool), 1.0, 0.25) == ["lost"] * 100


def test_frames_the_front_end_skipped_are_tracked_between_tracked_ones() -> None:
    t = np.arange(20) / 59.94
    looked = np.zeros(20, dtype=bool)
    looked[::2] = True  # every other frame, as at 59.94 fps
    tracked = looked.copy()
    tracked[10] = False  # looked at, no pose: frames 9 and 11 have a tracked neighbour on one side only
    s = frame_states(t, tracked, 1.0, 0.25, looked_at=looked)
    assert s[1] == s[3] == s[7] == "tracked"  # between two tracked looked-at frames
    assert s[9] == s[10] == s[11] == "inertial"  # bridged by the IMU across the failed frame
    assert s[19] == "inertial"  # after the last looked-at frame
    assert frame_states(t, tracked, 1.0, 0.25)[1] == "inertial"  # without looked_at: no visual pose, bridged


@pytest.mark.parametrize(("rate", "stride"), [(Fraction(30000, 1001), 1), (Fraction(60000, 1001), 2)])
def test_a_strided_read_gives_the_same_frames_at_their_own_indices(tmp_path: Path, rate: Fraction, stride: int) -> None:
    path = tmp_path / "clip.mp4"
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=rate)
        s.width, s.height, s.pix_fmt = 64, 48, "yuv420p"
        for k in range(9):
            img = np.full((48, 64, 3), 20 * k, np.uint8)
            for pkt in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(pkt)
        for pkt in s.encode(None):
            c.mux(pkt)
    assert frame_stride(path, 30.0) == stride
    every = dict(iter_frames(path))
    some = list(iter_frames(path, stride))
    assert [k for k, _ in some] == list(range(0, 9, stride))
    assert all(np.array_equal(g, every[k]) for k, g in some)


def test_umi_csv_layout() -> None:
    T = np.stack([se3.make_T(Rotation.from_rotvec([0, 0, 0.1 * k]), np.array([k, 2.0, 3.0])) for k in range(3)])
    text = umi_camera_trajectory_csv(np.array([0, 33_366_667, 66_733_333]), ["tracked", "inertial", "lost"], T,
                                     np.array([True, False, False]))
    lines = text.strip().split("\n")
    assert lines[0] == "frame_idx,timestamp,state,is_lost,is_keyframe,x,y,z,q_x,q_y,q_z,q_w"
    f = lines[1].split(",")
    assert f[:5] == ["0", "0.000000", "2", "false", "true"] and float(f[5]) == 0.0 and float(f[11]) == 1.0
    f = lines[2].split(",")
    q = Rotation.from_rotvec([0, 0, 0.1]).as_quat()  # x y z w
    assert f[2] == "3" and np.allclose([float(v) for v in f[8:12]], q, atol=1e-8)
    assert lines[3].split(",")[2:4] == ["4", "true"] and lines[3].endswith(",,,,,,,")


def _circle(t: np.ndarray) -> np.ndarray:
    """A camera moving on a 10 cm circle while yawing: poses (N,4,4)."""
    w = 1.5
    out = []
    for s in t:
        R = Rotation.from_euler("zyx", [0.5 * np.sin(w * s), 0.2 * np.sin(2 * w * s), 0.1]).as_matrix()
        out.append(se3.make_T(R, np.array([0.1 * np.cos(w * s), 0.1 * np.sin(w * s), 0.3 + 0.02 * np.sin(3 * s)])))
    return np.array(out)


def _imu(t: np.ndarray, g: np.ndarray, bias_g: np.ndarray, bias_a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ideal specific force and angular rate (camera frame) by finite differences of _circle."""
    h = 1e-4
    acc, gyr = [], []
    for s in t:
        T0, T1, T2 = _circle(np.array([s - h, s, s + h]))
        a_w = (T2[:3, 3] - 2 * T1[:3, 3] + T0[:3, 3]) / h**2
        R = T1[:3, :3]
        acc.append(R.T @ (a_w - g) + bias_a)
        dR = T1[:3, :3].T @ T2[:3, :3]
        gyr.append(Rotation.from_matrix(dR).as_rotvec() / h + bias_g)
    return np.array(acc), np.array(gyr)


def test_smoother_bridges_a_gap_with_the_imu() -> None:
    rng = np.random.default_rng(0)
    fps = 30.0
    t = np.arange(150) / fps
    T_true = _circle(t)
    g = np.array([0.0, 0.0, -9.80665])
    ti = np.arange(-0.05, t[-1] + 0.05, 1 / 200.0)
    acc, gyr = _imu(ti, g, np.array([0.003, -0.002, 0.001]), np.array([0.02, -0.03, 0.01]))
    acc += rng.normal(0, 0.017 * np.sqrt(200), acc.shape)
    gyr += rng.normal(0, 0.0015 * np.sqrt(200), gyr.shape)
    visual: list[np.ndarray | None] = []
    for k, T in enumerate(T_true):
        noisy = T.copy()
        noisy[:3, 3] += rng.normal(0, 0.001, 3)
        noisy[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.002, 3)).as_matrix() @ T[:3, :3]
        visual.append(None if 60 <= k < 69 else noisy)  # a 0.3 s stretch without vision
    visual[100] = se3.make_T(np.eye(3), np.array([1.0, 1.0, 1.0]))  # a gross visual outlier
    t_ns = (t * 1e9).astype(np.int64)
    res = smooth_video(t_ns, visual, (ti * 1e9).astype(np.int64), acc, gyr, g)
    assert res.state[60:69] == ["inertial"] * 9
    assert res.state[100] == "inertial" and not res.visual_used[100]
    assert res.state.count("tracked") == 150 - 10
    gap_err = np.linalg.norm(res.T_world_cam[60:69, :3, 3] - T_true[60:69, :3, 3], axis=1)
    assert gap_err.max() < 0.005
    all_err = np.linalg.norm(res.T_world_cam[:, :3, 3] - T_true[:, :3, 3], axis=1)
    assert all_err.mean() < 0.001  # smoothing beats the 1.7 mm (3D) visual noise


def test_a_hole_in_the_imu_is_not_integrated_across() -> None:
    """A second of IMU missing (a corrupted telemetry payload the reader skipped): the visual poses there
    are kept, all tracked, instead of being outvoted by one sample held over the hole."""
    rng = np.random.default_rng(1)
    t = np.arange(150) / 30.0
    T_true = _circle(t)
    g = np.array([0.0, 0.0, -9.80665])
    ti = np.arange(-0.05, t[-1] + 0.05, 1 / 200.0)
    acc, gyr = _imu(ti, g, np.zeros(3), np.zeros(3))
    hole = (ti > 2.0) & (ti < 3.0)
    visual = [T.copy() for T in T_true]
    for T in visual:
        T[:3, 3] += rng.normal(0, 0.001, 3)
    res = smooth_video((t * 1e9).astype(np.int64), list(visual), (ti[~hole] * 1e9).astype(np.int64), acc[~hole],
                       gyr[~hole], g)
    assert res.state == ["tracked"] * 150
    err = np.linalg.norm(res.T_world_cam[:, :3, 3] - T_true[:, :3, 3], axis=1)
    assert err[60:90].max() < 0.005


def test_smoother_without_any_visual_pose_is_all_lost() -> None:
    t_ns = np.arange(10, dtype=np.int64) * 33_000_000
    res = smooth_video(t_ns, [None] * 10, t_ns, np.zeros((10, 3)), np.zeros((10, 3)), np.array([0, 0, -9.8]))
    assert res.state == ["lost"] * 10 and np.isnan(res.T_world_cam).all()
    with pytest.raises(ValueError, match="visual poses"):
        smooth_video(t_ns, [None] * 3, t_ns, np.zeros((10, 3)), np.zeros((10, 3)), np.array([0, 0, -9.8]))


def test_calibrated_imu_rotation_replaces_the_model_mapping(tmp_path) -> None:
    import json

    from umi_ops.gopro.reader import R_CAM_GOPRO
    from umi_ops.slam.stage import load_imu_alignment

    assert load_imu_alignment(tmp_path) is None
    tilt = Rotation.from_euler("z", 2.0, degrees=True).as_matrix()
    (tmp_path / "imu_camera_alignment.json").write_text(json.dumps({
        "R_cam_imu": (tilt @ R_CAM_GOPRO).tolist(), "R_cam_imu_nominal": R_CAM_GOPRO.tolist(), "time_offset_s": 0.005}))
    got = load_imu_alignment(tmp_path)
    assert got is not None
    R_fix, offset_ns, _ = got
    assert np.allclose(R_fix, tilt) and offset_ns == 5_000_000


def _pnp_scene(n: int = 120) -> tuple[FisheyeIntrinsics, np.ndarray, np.ndarray, np.ndarray]:
    """A camera pose, world points in front of it and their pixels (a 640x480 fisheye)."""
    intr = FisheyeIntrinsics(640, 480, 250.0, 250.0, 319.5, 239.5, (0.02, -0.01, 0.0, 0.0), 29.97)
    rng = np.random.default_rng(3)
    T_wc = se3.make_T(Rotation.from_euler("xyz", [0.3, -0.2, 0.1]), np.array([0.1, -0.05, 0.4]))
    pc = np.column_stack([rng.uniform(-0.6, 0.6, n), rng.uniform(-0.45, 0.45, n), rng.uniform(0.4, 1.2, n)])
    xy = intr.project(pc)
    return intr, T_wc, se3.transform_points(T_wc, pc), xy


def test_a_frame_that_only_follows_tracks_refines_the_predicted_pose() -> None:
    intr, T_wc, X, xy = _pnp_scene()
    solver = _Solver(SimpleNamespace(intrinsics=intr), LocalizeOptions())  # type: ignore[arg-type]
    T_pred = T_wc @ se3.make_T(Rotation.from_rotvec([0.01, -0.015, 0.005]), np.array([0.008, -0.01, 0.006]))
    sol = solver.follow(T_pred, xy, X, min_inliers=25, min_fraction=0.9)
    assert sol is not None
    T, inl = sol
    assert inl.all()
    assert np.linalg.norm(T[:3, 3] - T_wc[:3, 3]) < 1e-4
    assert np.degrees(se3.rotation_angle(T[:3, :3], T_wc[:3, :3])) < 0.01


def test_following_gives_way_to_ransac_when_too_many_tracks_went_astray() -> None:
    intr, T_wc, X, xy = _pnp_scene()
    bad = xy.copy()
    bad[::3] += 25.0  # a third of the tracks jumped 35 px
    solver = _Solver(SimpleNamespace(intrinsics=intr), LocalizeOptions())  # type: ignore[arg-type]
    assert solver.follow(T_wc, bad, X, min_inliers=25, min_fraction=0.9) is None
    solved = solver.solve(bad, X)
    assert solved is not None
    T, inl = solved
    assert not inl[::3].any() and inl.sum() >= len(xy) - len(xy[::3])
    assert np.linalg.norm(T[:3, 3] - T_wc[:3, 3]) < 1e-3
