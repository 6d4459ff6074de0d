"""The GoPro -> OpenCV camera axis mapping, checked against UMI's calibration and real data."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from umi_ops.gopro.reader import R_CAM_GOPRO, camera_from_stored, orin_matrix

#: UMI's measured IMU-from-camera rotation (imu = R @ cam), ORB-SLAM3 Tbc of the HERO9 settings
#: calibrated with OpenICC, rounded. OpenICC feeds the calibration gopro-telemetry samples
#: permuted to the GoPro body order (X, Y, Z).
UMI_R_IMU_CAM_OPENICC = np.array([[-1, 0, 0], [0, 0, -1], [0, -1, 0]], dtype=float)
#: UMI's production setting (gopro10_maxlens_fisheye_setting_v1_720.yaml) IMU.T_b_c1 rotation:
#: perm_mat @ OpenICC calibration, i.e. applied to gopro-telemetry's stored order (Z, X, Y).
UMI_T_B_C1_STORED = np.array(
    [
        [0.00156717, -0.99997878, 0.00632289],
        [-0.99996531, -0.00161881, -0.00817069],
        [0.00818075, -0.00630987, -0.99994663],
    ]
)


def test_orin_letters_name_the_axis_of_each_channel() -> None:
    p = orin_matrix("zxY")  # HERO8: channel 0 = -Z, channel 1 = -X, channel 2 = +Y
    assert p @ np.array([1.0, 2.0, 3.0]) == pytest.approx([-2.0, 3.0, -1.0])  # (X, Y, Z)
    assert orin_matrix("XYZ") == pytest.approx(np.eye(3))
    with pytest.raises(ValueError, match="ORIN"):
        orin_matrix("XXY")


def test_gopro_to_camera_is_a_rotation_matching_umi() -> None:
    assert np.linalg.det(R_CAM_GOPRO) == pytest.approx(1.0)
    assert R_CAM_GOPRO.T == pytest.approx(UMI_R_IMU_CAM_OPENICC)
    # GoPro Z (up) is camera -y, Y (out of the back) is camera -z, X (camera's left) is camera -x.
    assert R_CAM_GOPRO @ [0, 0, 1] == pytest.approx([0, -1, 0])
    assert R_CAM_GOPRO @ [0, 1, 0] == pytest.approx([0, 0, -1])


def test_hero9_stored_order_matches_umi_production_extrinsics() -> None:
    m = camera_from_stored("ZXY")  # cam = m @ stored
    stored_from_cam = m.T
    assert stored_from_cam == pytest.approx(np.round(UMI_T_B_C1_STORED))
    assert np.abs(stored_from_cam - UMI_T_B_C1_STORED).max() < 0.01  # within ~0.5 degree
    # Reading UMI's OpenICC rotation as if it applied to the stored order would not match.
    assert not np.allclose(stored_from_cam, UMI_R_IMU_CAM_OPENICC)


@pytest.mark.parametrize(
    ("orin", "orio", "mtrx"),
    [
        ("YxZ", "ZXY", [0, 0, 1, 0, -1, 0, 1, 0, 0]),  # HERO7 / HERO6 (new firmware)
        ("zxY", "ZXY", [-1, 0, 0, 0, -1, 0, 0, 0, 1]),  # HERO8
        ("XzY", "ZXY", [0, -1, 0, 1, 0, 0, 0, 0, 1]),  # MAX (not symmetric: tests the row-major use)
    ],
)
def test_mtrx_path_agrees_with_orin(orin: str, orio: str, mtrx: list[float]) -> None:
    assert camera_from_stored(orin, orio, mtrx) == pytest.approx(camera_from_stored(orin))


def test_hero9_sample_gravity_agrees_with_grav_stream(shared_root: Path) -> None:
    """UMI's own HERO9 sample (gopro-telemetry output, stored order): an upright gripper."""
    p = shared_root / "real/umi/hero9_imu_data.json"
    if not p.is_file():
        pytest.skip(f"{p} is absent")
    streams = json.loads(p.read_text())["1"]["streams"]
    accl = np.array([s["value"] for s in streams["ACCL"]["samples"]])  # (N, 3) stored Z, X, Y
    grav = np.array([s["value"] for s in streams["GRAV"]["samples"]])  # gravity direction, camera frame
    cam = accl @ camera_from_stored("ZXY").T
    f = cam.mean(axis=0)
    assert np.linalg.norm(f) == pytest.approx(9.7, abs=0.4)
    down = -f / np.linalg.norm(f)
    g = grav.mean(axis=0) / np.linalg.norm(grav.mean(axis=0))
    assert down @ g > 0.999
    assert down[1] > 0.8  # gravity points down the image: the camera is upright
    wrong = accl @ UMI_R_IMU_CAM_OPENICC  # cam = R.T @ stored, the other reading
    assert (-wrong.mean(0) / np.linalg.norm(wrong.mean(0))) @ g < 0.5
