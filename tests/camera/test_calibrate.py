"""Camera calibration: a real fisheye set against its reference, a virtual GoPro video against
its ground truth (intrinsics, IMU rotation, time offset), and the refusals."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from umi_ops.camera.calibrate import (
    CalibrationError,
    ChessboardSpec,
    DetectionSet,
    board_from_options,
    calibrate,
    calibrate_input,
    detect_images,
    select_views,
)
from umi_ops.camera.fisheye import FisheyeIntrinsics
from umi_ops.camera.imu_align import align_imu_camera
from umi_ops.cli import app

# The ROS image_pipeline fisheye set: 8x6 inner corners, i.e. 9x7 squares (size does not matter).
REAL_BOARD = ChessboardSpec(cols=9, rows=7, square_size=0.108)


def _reference(shared: Path) -> dict[str, float]:
    import yaml

    ref = yaml.safe_load((shared / "real" / "fisheye_calibration" / "ost.yaml").read_text())
    K = ref["camera_matrix"]["data"]
    return {"fx": K[0], "fy": K[4], "cx": K[2], "cy": K[5], "w": ref["image_width"], "h": ref["image_height"]}


def test_real_fisheye_set_matches_its_reference(shared_dir: Path, tmp_path: Path) -> None:
    folder = shared_dir / "real" / "fisheye_calibration"
    ref = _reference(shared_dir)
    cal = calibrate_input(folder, REAL_BOARD, tmp_path)
    i = cal.result.intrinsics
    assert (i.width, i.height) == (ref["w"], ref["h"])
    assert len(cal.result.views) >= 20
    assert abs(i.fx / ref["fx"] - 1) < 0.005 and abs(i.fy / ref["fy"] - 1) < 0.005
    assert abs(i.cx - ref["cx"]) < 1.0 and abs(i.cy - ref["cy"]) < 1.0
    assert cal.result.rms_px < 1.0
    # Written in UMI's layout and read back by the project's loader; report and picture beside it.
    back = FisheyeIntrinsics.load(tmp_path / "camera_intrinsics.json")
    assert back.fx == pytest.approx(i.fx) and back.k == pytest.approx(i.k)
    report = json.loads((tmp_path / "calibration_report.json").read_text())
    assert report["n_views"] == len(cal.result.views) and len(report["views"]) == report["n_views"]
    assert 0.3 < report["coverage"] <= 1.0
    png = cv2.imread(str(tmp_path / "calibration.png"))
    assert png is not None and png.shape[:2] == (ref["h"], ref["w"])
    assert cal.alignment is None  # images carry no IMU


def test_view_selection_caps_and_spreads(shared_dir: Path) -> None:
    det = detect_images(shared_dir / "real" / "fisheye_calibration", REAL_BOARD)
    idx = select_views(det, max_views=10)
    assert len(idx) == 10 and len(set(idx)) == 10
    chosen = DetectionSet(det.source, det.board, det.width, det.height, [det.detections[i] for i in idx], 10)
    from umi_ops.camera.calibrate import coverage_fraction

    # Ten well-chosen views cover most of what all 24 cover.
    full = coverage_fraction(det.detections, det.width, det.height)
    assert coverage_fraction(chosen.detections, det.width, det.height) >= 0.8 * full


# ----------------------------------------------------------------------------- virtual camera
@pytest.fixture(scope="module")
def virtual_video(tmp_path_factory: pytest.TempPathFactory):
    from umi_ops.sim.calibration_video import CalibrationVideoConfig, record_calibration_video

    cfg = CalibrationVideoConfig(width=640, height=480, duration_s=5.0, time_offset_s=0.005, seed=1)
    return record_calibration_video(tmp_path_factory.mktemp("calib") / "GX010001.MP4", cfg)


@pytest.mark.slow
def test_virtual_video_recovers_intrinsics_and_imu(virtual_video, tmp_path: Path) -> None:
    truth = virtual_video
    b = truth.board
    board = board_from_options("charuco", f"{b.cols}x{b.rows}", b.square_size, b.marker_size, b.dictionary)
    cal = calibrate_input(truth.path, board, tmp_path)
    i, g = cal.result.intrinsics, truth.intrinsics
    assert abs(i.fx / g.fx - 1) < 0.003 and abs(i.fy / g.fy - 1) < 0.003
    assert abs(i.cx - g.cx) < 1.0 and abs(i.cy - g.cy) < 1.0
    assert i.fps == pytest.approx(g.fps, rel=1e-6)
    al = cal.alignment
    assert al is not None, cal.alignment_note
    err_deg = np.degrees(Rotation.from_matrix(truth.R_cam_imu.T @ al.R_cam_imu).magnitude())
    assert err_deg < 0.5
    assert abs(al.time_offset_s - truth.time_offset_s) < 0.002
    # The misalignment baked in (about 1.3 deg) is seen against the model's nominal axes.
    true_dev = np.degrees(Rotation.from_matrix(truth.R_cam_imu_nominal.T @ truth.R_cam_imu).magnitude())
    assert al.deviation_deg == pytest.approx(true_dev, abs=0.5)
    saved = json.loads((tmp_path / "imu_camera_alignment.json").read_text())
    assert np.allclose(saved["R_cam_imu"], al.R_cam_imu) and saved["time_offset_s"] == al.time_offset_s


@pytest.mark.slow
def test_cli_prints_the_fit_and_the_imu(virtual_video, tmp_path: Path) -> None:
    b = virtual_video.board
    r = CliRunner().invoke(app, [
        "calibrate-camera", str(virtual_video.path), "--board", "charuco", "--squares", f"{b.cols}x{b.rows}",
        "--square-size", str(b.square_size), "--marker-size", str(b.marker_size), "--dict", b.dictionary,
        "--out", str(tmp_path), "--every", "2",
    ])
    assert r.exit_code == 0, r.output
    assert "RMS" in r.output and "fx" in r.output and "time offset" in r.output
    assert (tmp_path / "camera_intrinsics.json").is_file() and (tmp_path / "calibration.png").is_file()


def test_imu_alignment_on_exact_rotations() -> None:
    """Known rotation, offset and bias; camera poses at 30 Hz with pose noise, gyro at 200 Hz."""
    rng = np.random.default_rng(4)
    t_dense = np.arange(0, 8, 0.0005)
    f = rng.uniform(0.3, 1.5, (3, 3))
    w_true = np.sum(np.sin(2 * np.pi * f[None] * t_dense[:, None, None] + rng.uniform(0, 6, (3, 3))), axis=2)
    R_wc = [np.eye(3)]
    for k in range(1, len(t_dense)):
        R_wc.append(R_wc[-1] @ Rotation.from_rotvec(0.5 * (w_true[k] + w_true[k - 1]) * 0.0005).as_matrix())
    R_wc_a = np.stack(R_wc)
    R_cam_imu = Rotation.from_euler("xyz", [170, -5, 92], degrees=True).as_matrix()
    offset, bias = 0.0123, np.array([0.01, -0.02, 0.005])
    frame_t = np.arange(0.5, 7.5, 1 / 30)
    idx = np.rint(frame_t / 0.0005).astype(int)
    noise = Rotation.from_rotvec(rng.normal(0, 0.001, (len(idx), 3))).as_matrix()
    R_cam_board = np.swapaxes(R_wc_a[idx] @ noise, 1, 2)  # board = world, static
    gyro_t = np.arange(0.0, 8.0, 0.005)
    w_cam = np.stack([np.interp(gyro_t - offset, t_dense, w_true[:, i]) for i in range(3)], axis=1)
    gyro = w_cam @ R_cam_imu + bias  # w_imu = R^T w_cam + b
    al = align_imu_camera(frame_t, R_cam_board, gyro_t, gyro)
    assert np.degrees(Rotation.from_matrix(R_cam_imu.T @ al.R_cam_imu).magnitude()) < 0.1
    assert abs(al.time_offset_s - offset) < 0.0005
    assert np.allclose(al.gyro_bias, bias, atol=0.005)


# ----------------------------------------------------------------------------- refusals
def _board_views(folder: Path, n: int, spread: float, scale: float, seed: int = 0) -> Path:
    """``n`` synthetic 640x480 views of a 9x7-square chessboard, its centre within ``spread`` of
    the image centre (fraction of the size), ``scale`` of the image width wide."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    sq = 40
    board = np.kron((np.indices((7, 9)).sum(axis=0) % 2) * 255, np.ones((sq, sq))).astype(np.uint8)
    board = cv2.copyMakeBorder(board, sq, sq, sq, sq, cv2.BORDER_CONSTANT, value=255)
    h, w = board.shape
    for k in range(n):
        s = scale * 640 / w
        c = np.array([320.0, 240.0]) + rng.uniform(-spread, spread, 2) * np.array([640, 480])
        src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
        dst = (src - np.float32([w / 2, h / 2])) * s + c.astype(np.float32)
        dst += rng.uniform(-0.04, 0.04, (4, 2)).astype(np.float32) * w * s  # a little perspective
        H = cv2.getPerspectiveTransform(src, dst.astype(np.float32))
        img = cv2.warpPerspective(board, H, (640, 480), borderValue=(90,))
        cv2.imwrite(str(folder / f"view{k:02d}.png"), cv2.GaussianBlur(img, (3, 3), 0.8))
    return folder


def test_refuses_too_few_boards(tmp_path: Path) -> None:
    folder = _board_views(tmp_path / "few", 3, 0.15, 0.4)
    with pytest.raises(CalibrationError, match=r"found in only 3 of 3 images") as e:
        calibrate(detect_images(folder, REAL_BOARD))
    assert str(folder) in str(e.value)


def test_refuses_boards_only_in_the_centre(tmp_path: Path) -> None:
    folder = _board_views(tmp_path / "centre", 10, 0.02, 0.3)
    det = detect_images(folder, REAL_BOARD)
    assert len(det.detections) == 10
    with pytest.raises(CalibrationError, match="near the image centre"):
        calibrate(det)
    # The CLI says why, exits 2 and writes nothing.
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["calibrate-camera", str(folder), "--board", "chessboard", "--squares", "9x7",
                                 "--square-size", "0.02", "--out", str(out)])
    assert r.exit_code == 2 and "near the image centre" in r.output
    assert not out.exists()


def test_bad_board_options_are_clear() -> None:
    with pytest.raises(ValueError, match="7x5"):
        board_from_options("charuco", "seven", 0.03, 0.022)
    with pytest.raises(ValueError, match="marker_size"):
        board_from_options("charuco", "7x5", 0.03, 0.04)
    with pytest.raises(ValueError, match="unknown ArUco dictionary"):
        board_from_options("charuco", "7x5", 0.03, 0.022, "DICT_9X9_1")


def test_refuses_too_little_coverage(tmp_path: Path) -> None:
    """Small boards in two opposite corners: they span the image, yet leave most of it empty."""
    folder = tmp_path / "diagonal"
    for k, f in enumerate([-0.3, 0.3] * 5):
        _board_views(folder / "tmp", 1, 0.0, 0.22, seed=k)
        img = cv2.imread(str(folder / "tmp" / "view00.png"), cv2.IMREAD_GRAYSCALE)
        M = np.float32([[1, 0, f * 640], [0, 1, f * 480]])
        cv2.imwrite(str(folder / f"d{k:02d}.png"), cv2.warpAffine(img, M, (640, 480), borderValue=(90,)))
    det = detect_images(folder, REAL_BOARD)
    assert len(det.detections) >= 8
    with pytest.raises(CalibrationError, match=r"cover only \d+% of the image"):
        calibrate(det)
