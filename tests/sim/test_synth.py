"""The virtual session: what `umi synth` writes is what a real UMI GoPro session would hold."""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pyarrow.parquet as pq
import pytest

from umi_ops import se3
from umi_ops.camera.fisheye import FisheyeIntrinsics
from umi_ops.config import UmiHardware
from umi_ops.gopro.reader import read_gopro
from umi_ops.sim.imu import ImuNoise

HW = UmiHardware()


def _manifest(summary) -> dict:
    return json.loads((summary.scene_dir / "ground_truth" / "session.json").read_text())


def test_layout_of_a_session(tiny_session) -> None:
    d = tiny_session.scene_dir
    files = sorted(p.name for p in (d / "raw_videos").iterdir())
    assert files == ["GH010001.MP4", "GH010002.MP4", "GH010003.MP4"]
    m = _manifest(tiny_session)
    assert [v["role"] for v in m["videos"]] == ["mapping", "gripper_calibration", "demo"]
    for v in m["videos"]:
        stem = Path(v["file_name"]).stem
        assert (d / "ground_truth" / f"{stem}.parquet").is_file()
        assert (d / "ground_truth" / f"{stem}_imu.parquet").is_file()
    intr = FisheyeIntrinsics.load(d / "camera_intrinsics.json")
    assert (intr.width, intr.height) == (160, 120)
    import cv2

    masks = {n: cv2.imread(str(d / "masks" / f"mask_{n}.png"), cv2.IMREAD_GRAYSCALE) > 0
             for n in ("mirror", "lens", "finger_only", "gripper_only", "slam_mask")}
    assert all(m.shape == (120, 160) for m in masks.values())
    assert masks["mirror"].any() and masks["finger_only"].any()
    assert np.all(masks["slam_mask"][masks["mirror"] | masks["gripper_only"]])  # SLAM masks both
    assert np.all(masks["gripper_only"][masks["finger_only"] & ~masks["mirror"]])
    ys = np.nonzero(masks["finger_only"])[0]
    assert ys.min() > 0.5 * 120  # fingers at the bottom of the image
    assert not list(d.rglob("*.partial")) and not list((d.parent.parent / "tmp").iterdir())


def test_mp4s_read_back_as_a_hero9(tiny_session) -> None:
    m = _manifest(tiny_session)
    serials = {v["serial"] for v in m["videos"]}
    assert len(serials) == 1 and next(iter(serials)).startswith("C3441")
    for v in m["videos"]:
        path = tiny_session.scene_dir / "raw_videos" / v["file_name"]
        g = read_gopro(path)
        assert g.model == "HERO9 Black" and g.serial == v["serial"]
        assert g.video is not None and g.video.fps == Fraction(30000, 1001)
        assert (g.video.width, g.video.height, g.video.n_frames) == (160, 120, v["n_frames"])
        assert g.start_t_ns == v["start_time_ns"]
        gt = pq.read_table(tiny_session.scene_dir / "ground_truth" / f"{path.stem}.parquet")
        assert gt.num_rows == v["n_frames"]
        assert gt.column("t_ns")[0].as_py() == v["start_time_ns"]
    with av.open(str(tiny_session.scene_dir / "raw_videos" / m["videos"][-1]["file_name"])) as c:
        n = sum(1 for _ in c.decode(c.streams.video[0]))
    assert n == m["videos"][-1]["n_frames"]


def test_imu_in_the_file_matches_ground_truth(tiny_session) -> None:
    noise = ImuNoise()
    for v in _manifest(tiny_session)["videos"]:
        stem = Path(v["file_name"]).stem
        g = read_gopro(tiny_session.scene_dir / "raw_videos" / v["file_name"])
        truth = pq.read_table(tiny_session.scene_dir / "ground_truth" / f"{stem}_imu.parquet").to_pydict()
        n = len(truth["t_ns"])
        assert g.accl is not None and g.gyro is not None
        assert abs(len(g.accl.t_ns) - n) <= 1 and g.accl.rate_hz == pytest.approx(200, rel=0.01)
        k = min(n, len(g.accl.t_ns))
        dt = np.abs(g.accl.t_ns[:k] - np.asarray(truth["t_ns"][:k]))
        assert dt.max() < 1_000_000  # within 1 ms (the sample clock's jitter is 25 us)
        a_true = np.stack([np.add(truth[f"a{c}_true"], truth[f"a{c}_bias"]) for c in "xyz"], axis=1)[:k]
        g_true = np.stack([np.add(truth[f"g{c}_true"], truth[f"g{c}_bias"]) for c in "xyz"], axis=1)[:k]
        ra, rg = g.accl.xyz[:k] - a_true, g.gyro.xyz[:k] - g_true
        sa, sg = noise.accel_noise * np.sqrt(noise.rate_hz), noise.gyro_noise * np.sqrt(noise.rate_hz)
        assert np.all(np.abs(ra.mean(axis=0)) < 0.1) and np.all(ra.std(axis=0) < 1.3 * sa)
        assert np.all(np.abs(rg.mean(axis=0)) < 0.01) and np.all(rg.std(axis=0) < 1.3 * sg)
        if v["role"] != "mapping":  # held still while recording starts: the accelerometer reads gravity
            still = np.linalg.norm(g.accl.xyz[:40].mean(axis=0))
            assert still == pytest.approx(9.81, abs=0.4)


def test_calibration_video_opens_and_closes_five_times(tiny_session) -> None:
    v = next(v for v in _manifest(tiny_session)["videos"] if v["role"] == "gripper_calibration")
    w = np.asarray(pq.read_table(tiny_session.scene_dir / "ground_truth" /
                                 f"{Path(v['file_name']).stem}.parquet").column("gripper_width"))
    assert w.min() < 0.005 and w.max() > 0.075
    crossings = np.count_nonzero(np.diff(np.sign(w - 0.04)) != 0)
    assert crossings >= 10


def test_mapping_keeps_the_table_tag_in_view(tiny_session) -> None:
    v = next(v for v in _manifest(tiny_session)["videos"] if v["role"] == "mapping")
    gt = pq.read_table(tiny_session.scene_dir / "ground_truth" / f"{Path(v['file_name']).stem}.parquet").to_pydict()
    T_world_cam = se3.poses_from_columns("cam", gt)
    centre_cam = np.einsum("nij,j->ni", se3.inv(T_world_cam), np.array([0, 0, 0, 1.0]))[:, :3]
    theta = np.degrees(np.arccos(centre_cam[:, 2] / np.linalg.norm(centre_cam, axis=1)))
    assert np.mean(theta < 60) > 0.6


def test_demo_ground_truth_is_consistent(tiny_session) -> None:
    m = _manifest(tiny_session)
    v = next(v for v in m["videos"] if v["role"] == "demo")
    gt = pq.read_table(tiny_session.scene_dir / "ground_truth" / f"{Path(v['file_name']).stem}.parquet").to_pydict()
    T_cam, T_tcp = se3.poses_from_columns("cam", gt), se3.poses_from_columns("tcp", gt)
    np.testing.assert_allclose(T_cam @ HW.gripper.T_cam_tcp, T_tcp, atol=1e-9)
    t = np.asarray(gt["t_ns"])
    np.testing.assert_allclose(np.diff(t), 1e9 * 1001 / 30000, atol=1)
    cup, saucer = se3.poses_from_columns("cup", gt), se3.poses_from_columns("saucer", gt)
    assert np.linalg.norm(cup[-1, :2, 3] - saucer[-1, :2, 3]) < 0.02
    assert np.linalg.norm(cup[0, :2, 3] - cup[-1, :2, 3]) > 0.2
    assert v["task_info"]["turn_direction"] in ("cw", "ccw")


def test_bimanual_session_two_cameras_synced(tiny_bimanual) -> None:
    m = _manifest(tiny_bimanual)
    serials = {c["serial"] for c in m["cameras"]}
    assert len(serials) == 2
    demos = [v for v in m["videos"] if v["role"] == "demo"]
    assert len(demos) == 2 and demos[0]["pair_id"] == demos[1]["pair_id"] is not None
    assert {v["camera"] for v in demos} == {0, 1}
    # camera clock minus true time, per camera: what remains after sync is at most 1/60 s
    offset = [v["start_time_ns"] - v["t0"] * 1e9 for v in sorted(demos, key=lambda v: v["camera"])]
    assert 0 < abs(offset[1] - offset[0]) <= 1e9 / 60
    for role in ("mapping", "gripper_calibration"):
        assert {v["camera"] for v in m["videos"] if v["role"] == role} == {0, 1}
    box_z = [np.max(pq.read_table(tiny_bimanual.scene_dir / "ground_truth" /
                                  f"{Path(v['file_name']).stem}.parquet").column("box_z")) for v in demos]
    assert min(box_z) > 0.1  # lifted
    for v in demos:
        assert read_gopro(tiny_bimanual.scene_dir / "raw_videos" / v["file_name"]).serial == v["serial"]


def test_plans_are_deterministic(tmp_path, make_tiny_config) -> None:
    tiny_config = make_tiny_config
    from umi_ops.sim.session import plan_for, schedule
    from umi_ops.sim.tasks import get_task

    cfg = tiny_config(tmp_path)
    assert schedule(cfg) == schedule(cfg)
    a = plan_for(cfg, get_task(cfg.task), "demo", 0, 0, HW.gripper.T_cam_tcp)
    b = plan_for(cfg, get_task(cfg.task), "demo", 0, 0, HW.gripper.T_cam_tcp)
    np.testing.assert_array_equal(a.trajectories[0].p_tcp, b.trajectories[0].p_tcp)


def test_motion_blur_only_where_the_image_moves() -> None:
    from scipy.spatial.transform import Rotation

    from umi_ops.sim.motion import DENSE_RATE_HZ, DenseTrajectory
    from umi_ops.sim.session import blur_subframes

    t = np.arange(0, 2.0, 1 / DENSE_RATE_HZ)
    yaw = np.where(t < 1.0, 0.0, 3.0 * (t - 1.0))  # still for 1 s, then turning at 3 rad/s
    R = Rotation.from_euler("z", yaw[:, None]).as_matrix()
    traj = DenseTrajectory(t=t, p_tcp=np.zeros((len(t), 3)), R=R, width=np.zeros(len(t)))
    frames = np.arange(0.1, 1.9, 1 / 30)
    n = blur_subframes(traj, frames, 1 / 120, 189.0)
    assert np.all(n[frames < 0.95] == 1)
    assert np.all(n[frames > 1.05] >= 3)  # 3 rad/s * 8.3 ms * 189 px = 4.7 px of blur
    assert np.all(blur_subframes(traj, frames, 0.0, 189.0) == 1)


def test_same_seed_same_bytes(tmp_path, make_tiny_config) -> None:
    """Deterministic by default: one recording rendered twice gives byte-identical MP4 and ground truth."""
    import hashlib

    from umi_ops.sim.session import render_video, schedule

    cfg = make_tiny_config(tmp_path, mapping_s=1.0)
    job = schedule(cfg)[0]
    digests = []
    for k in range(2):
        out = tmp_path / f"run{k}"
        (out / "raw_videos").mkdir(parents=True)
        render_video(cfg, job, out)
        digests.append([hashlib.sha256(p.read_bytes()).hexdigest() for p in
                        (out / "raw_videos" / job.file_name, out / "ground_truth" / "GH010001.parquet")])
    assert digests[0] == digests[1]
