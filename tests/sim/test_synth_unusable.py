"""An unusable stretch inside a demo (blank surface or extreme blur): flagged in the ground truth,
featureless in the video, while the true motion and the IMU go on."""

from __future__ import annotations

import json
import re
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from umi_ops import se3
from umi_ops.config import UmiHardware
from umi_ops.gopro.reader import read_gopro

FPS = float(Fraction(30000, 1001))
N_STRETCH = round(0.3 * FPS)  # 9 frames


@pytest.fixture(scope="module")
def blank_session(tmp_path_factory: pytest.TempPathFactory, make_tiny_config):
    from umi_ops.sim.session import synthesize

    root = tmp_path_factory.mktemp("umi_unusable")
    return synthesize(make_tiny_config(root, mapping_s=1.0, unusable_s=0.3, unusable_kind="blank"))


@pytest.fixture(scope="module")
def blur_demo(tmp_path_factory: pytest.TempPathFactory, make_tiny_config):
    """Only the demo video of a "blur" session (the same config otherwise) and the session's masks."""
    from umi_ops.sim.gripper import GripperModel
    from umi_ops.sim.render import build_maps, region_masks
    from umi_ops.sim.session import gripper_masks, render_video, schedule

    root = tmp_path_factory.mktemp("umi_unusable_blur")
    cfg = make_tiny_config(root, mapping_s=1.0, unusable_s=0.3, unusable_kind="blur")
    job = next(j for j in schedule(cfg) if j.role == "demo")
    out = root / "scene"
    for sub in ("raw_videos", "masks"):
        (out / sub).mkdir(parents=True)
    gm = GripperModel(geometry=UmiHardware().gripper, mirrors_enabled=cfg.mirrors)
    masks = region_masks(build_maps(cfg.intrinsics, gm, cfg.face_size, np.radians(cfg.fov_deg / 2)))
    masks.update(gripper_masks(cfg, gm, masks["mirror"]))
    for name, mask in masks.items():
        cv2.imwrite(str(out / "masks" / f"mask_{name}.png"), mask)
    return render_video(cfg, job, out), out


def _manifest(scene_dir: Path) -> dict:
    return json.loads((scene_dir / "ground_truth" / "session.json").read_text())


def _demo(scene_dir: Path) -> dict:
    return next(v for v in _manifest(scene_dir)["videos"] if v["role"] == "demo")


def _frames(path: Path) -> list[np.ndarray]:
    with av.open(str(path)) as c:
        return [f.to_ndarray(format="gray") for f in c.decode(c.streams.video[0])]


def _feature_mask(scene_dir: Path) -> np.ndarray:
    """The fisheye circle (eroded) minus the gripper and mirrors (dilated): where SLAM tracks."""
    lens = cv2.imread(str(scene_dir / "masks" / "mask_lens.png"), cv2.IMREAD_GRAYSCALE)
    slam = cv2.imread(str(scene_dir / "masks" / "mask_slam_mask.png"), cv2.IMREAD_GRAYSCALE)
    k = np.ones((7, 7), np.uint8)
    return ((cv2.erode(lens, k) > 0) & ~(cv2.dilate(slam, k) > 0)).astype(np.uint8) * 255


def test_stretch_is_recorded_in_the_ground_truth(blank_session) -> None:
    d = blank_session.scene_dir
    m = _manifest(d)
    assert m["unusable_s"] == 0.3 and m["unusable_kind"] == "blank"
    for v in m["videos"]:
        gt = pq.read_table(d / "ground_truth" / f"{Path(v['file_name']).stem}.parquet")
        assert gt.column_names[-1] == "unusable" and gt.schema.field("unusable").type == "bool"
        assert gt.column_names[:3] == ["frame_idx", "t_ns", "t_true_s"]
        flags = gt.column("unusable").to_numpy(zero_copy_only=False)
        if v["role"] != "demo":
            assert v["unusable"] is None and not flags.any()
            continue
        s, e = v["unusable"]
        assert e - s == N_STRETCH
        assert s >= FPS and e <= v["n_frames"] - FPS  # away from the first and last second
        assert np.array_equal(np.nonzero(flags)[0], np.arange(s, e))


def test_same_seed_same_stretch(make_tiny_config, tmp_path) -> None:
    from umi_ops.sim.session import schedule, unusable_frames

    cfg = make_tiny_config(tmp_path, demos=3, unusable_s=0.3)
    spans = [unusable_frames(cfg, j) for j in schedule(cfg)]
    assert spans == [unusable_frames(cfg, j) for j in schedule(cfg)]
    assert spans[:2] == [None, None] and all(sp is not None for sp in spans[2:])
    only = make_tiny_config(tmp_path, demos=3, unusable_s=0.3, unusable_demos=[1])
    assert only.unusable_demos == (1,)
    assert [unusable_frames(only, j) is not None for j in schedule(only)] == [False, False, False, True, False]
    off = make_tiny_config(tmp_path, demos=3)
    assert all(unusable_frames(off, j) is None for j in schedule(off))


def _sift_counts(frames: list[np.ndarray], mask: np.ndarray, ks: range) -> list[int]:
    sift = cv2.SIFT_create()
    return [len(sift.detect(frames[k], mask)) for k in ks]


def _check_featureless(video: Path, scene_dir: Path, span: list[int]) -> None:
    s, e = span
    frames = _frames(video)
    mask = _feature_mask(scene_dir)
    before = _sift_counts(frames, mask, range(s - 6, s))
    inside = _sift_counts(frames, mask, range(s, e))
    after = _sift_counts(frames, mask, range(e, e + 4))
    assert min(before) >= 15, before  # a normal frame has texture to track
    assert sum(inside) / len(inside) < 0.05 * sum(before) / len(before), (before, inside)
    assert min(after) > 0.5 * sum(before) / len(before), (before, after)  # normal again right after


def test_blank_frames_are_featureless(blank_session) -> None:
    d = blank_session.scene_dir
    v = _demo(d)
    _check_featureless(d / "raw_videos" / v["file_name"], d, v["unusable"])
    # Nearly uniform: beyond the smooth shading only sensor noise and codec residue remain.
    frames = _frames(d / "raw_videos" / v["file_name"])
    mask = _feature_mask(d) > 0
    w = mask.astype(np.float32)

    def detail(img: np.ndarray) -> float:  # std of what a smooth (masked) fit leaves
        x = img.astype(np.float32)
        smooth = cv2.GaussianBlur(x * w, (0, 0), 4) / np.maximum(cv2.GaussianBlur(w, (0, 0), 4), 1e-6)
        return float(np.std((x - smooth)[mask]))

    s, e = v["unusable"]
    assert detail(frames[s - 1]) > 8.0
    for k in range(s, e):
        assert detail(frames[k]) < 4.0
        assert 100 < np.median(frames[k][mask]) < 240  # a light gray-white card


def test_blur_frames_are_featureless(blur_demo) -> None:
    v, out = blur_demo
    assert v["unusable"][1] - v["unusable"][0] == N_STRETCH
    _check_featureless(out / "raw_videos" / v["file_name"], out, v["unusable"])


def test_motion_and_imu_go_on_through_the_stretch(blank_session, make_tiny_config) -> None:
    from umi_ops.sim.session import plan_for
    from umi_ops.sim.tasks import get_task

    d = blank_session.scene_dir
    v = _demo(d)
    s, e = v["unusable"]
    stem = Path(v["file_name"]).stem
    # Ground truth: the planned (true) motion, frame for frame, the stretch included.
    gt = pq.read_table(d / "ground_truth" / f"{stem}.parquet").to_pydict()
    hw = UmiHardware()
    cfg = make_tiny_config(d, mapping_s=1.0)
    traj = plan_for(cfg, get_task(cfg.task), "demo", 0, 0, hw.gripper.T_cam_tcp).trajectories[0]
    t = np.asarray(gt["t_true_s"]) + v["t0"]
    T_true = traj.T_world_cam(t, hw.gripper.T_cam_tcp)
    T_gt = se3.poses_from_columns("cam", gt)
    assert np.abs(T_gt[:, :3, 3] - T_true[:, :3, 3]).max() < 1e-6
    step = np.linalg.norm(np.diff(T_gt[:, :3, 3], axis=0), axis=1)
    assert step[s - 1 : e].max() > 0  # the gripper keeps moving
    # IMU: the file's samples run through the stretch at the usual 200 Hz, with no gap.
    g = read_gopro(d / "raw_videos" / v["file_name"])
    assert g.accl is not None and g.gyro is not None
    t0_ns, t1_ns = gt["t_ns"][s], gt["t_ns"][e - 1]
    for series in (g.accl, g.gyro):
        ts = np.asarray(series.t_ns)
        inside = (ts >= t0_ns) & (ts <= t1_ns)
        assert inside.sum() >= 0.9 * 200 * (t1_ns - t0_ns) / 1e9
        window = ts[(ts >= t0_ns - 50_000_000) & (ts <= t1_ns + 50_000_000)]
        assert np.diff(window).max() < 2 * 1e9 / 200
    imu = pq.read_table(d / "ground_truth" / f"{stem}_imu.parquet").column("t_ns").to_numpy()
    assert ((imu >= t0_ns) & (imu <= t1_ns)).sum() >= 0.9 * 200 * (t1_ns - t0_ns) / 1e9


@pytest.mark.parametrize(("kw", "message"), [
    ({"unusable_s": -0.1}, "--unusable-s must be in [0, 5]"),
    ({"unusable_s": float("nan")}, "--unusable-s must be in [0, 5]"),
    ({"unusable_s": 6.0}, "--unusable-s must be in [0, 5]"),
    ({"unusable_s": 0.3, "unusable_kind": "fog"}, "--unusable-kind must be one of blank, blur"),
    ({"unusable_s": 0.3, "unusable_demos": (1,)}, "--unusable-demos must be in [0, 1)"),
    ({"unusable_s": 0.3, "unusable_demos": ("a",)}, "--unusable-demos must be demo indices"),
    ({"unusable_demos": (0,)}, "--unusable-demos needs --unusable-s > 0"),
])
def test_invalid_options_raise(make_tiny_config, tmp_path, kw: dict, message: str) -> None:
    from umi_ops.sim.session import SynthError

    with pytest.raises(SynthError, match=re.escape(message)):
        make_tiny_config(tmp_path, **kw)


def test_too_short_demo_is_refused(make_tiny_config, tmp_path) -> None:
    from dataclasses import replace

    from umi_ops.sim.session import SynthError, schedule, unusable_frames

    cfg = make_tiny_config(tmp_path, unusable_s=0.3)
    job = replace(next(j for j in schedule(cfg) if j.role == "demo"), n_frames=60)  # 2 s
    with pytest.raises(SynthError, match="too short for a 0.3 s unusable stretch"):
        unusable_frames(cfg, job)


def test_cli_refuses_a_bad_kind(tmp_path) -> None:
    from typer.testing import CliRunner

    from umi_ops.cli import app

    r = CliRunner().invoke(app, ["synth", "--data-root", str(tmp_path), "--unusable-s", "0.3",
                                 "--unusable-kind", "smoke"])
    assert r.exit_code == 2 and "--unusable-kind must be one of blank, blur" in r.output
    r = CliRunner().invoke(app, ["synth", "--data-root", str(tmp_path), "--unusable-s", "0.3",
                                 "--unusable-demos", "0,x"])
    assert r.exit_code == 2 and "comma-separated demo indices" in r.output
    assert not (tmp_path / "sessions").exists() or not any((tmp_path / "sessions").iterdir())
