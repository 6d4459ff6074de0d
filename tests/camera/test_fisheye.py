import json

import cv2
import numpy as np
import pytest

from umi_ops.camera.fisheye import UMI_HERO9_2_7K, FisheyeIntrinsics


def test_projection_matches_opencv_fisheye() -> None:
    cam = UMI_HERO9_2_7K.scaled(640, 480)
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(200, 3))
    pts[:, 2] = np.abs(pts[:, 2]) + 0.1
    ref, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.D)
    np.testing.assert_allclose(cam.project(pts), ref.reshape(-1, 2), atol=1e-9)


def test_unproject_inverts_project_beyond_90_degrees() -> None:
    cam = UMI_HERO9_2_7K.scaled(640, 480)
    th = np.radians(np.linspace(0, 100, 50))
    rays = np.stack([np.sin(th) * 0.6, np.sin(th) * 0.8, np.cos(th)], axis=1)
    np.testing.assert_allclose(cam.unproject(cam.project(rays)), rays, atol=1e-9)


def test_umi_json_round_trip(tmp_path) -> None:
    path = UMI_HERO9_2_7K.save(tmp_path / "intr.json")
    back = FisheyeIntrinsics.load(path)
    assert back == UMI_HERO9_2_7K


def test_reads_umi_shared_file(shared_dir) -> None:
    p = shared_dir / "real/umi/gopro_intrinsics_2_7k.json"
    if not p.exists():
        pytest.skip(f"{p} absent")
    cam = FisheyeIntrinsics.load(p)
    data = json.loads(p.read_text())
    assert cam.width == 2704 and cam.height == 2028
    assert cam.fx == pytest.approx(data["intrinsics"]["focal_length"])
    assert cam == UMI_HERO9_2_7K


def test_bad_json_names_the_file(tmp_path) -> None:
    p = tmp_path / "bad.json"
    p.write_text('{"intrinsic_type": "FISHEYE"}')
    with pytest.raises(ValueError, match="bad.json"):
        FisheyeIntrinsics.load(p)
