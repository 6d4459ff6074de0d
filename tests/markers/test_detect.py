"""detect_frame on images made in the test: a tag drawn where the fisheye model puts it."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from umi_ops import se3
from umi_ops.camera.fisheye import UMI_HERO9_2_7K
from umi_ops.config import TagConfig
from umi_ops.markers.detect import TAG_DETECTIONS_SCHEMA, TagDetector, detect_frame, detections_table

INTR = UMI_HERO9_2_7K.scaled(640, 480)


def draw_tag(tag_id: int, size: float, T_cam_tag: np.ndarray, dictionary: str = "DICT_4X4_50") -> np.ndarray:
    """A grey image with tag ``tag_id`` (white quiet zone) at pose ``T_cam_tag``, warped through the fisheye
    model point by point (cv2.remap of the exact projection, not a homography)."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    n = 400
    marker = cv2.aruco.generateImageMarker(d, tag_id, n)
    pad = n // 4
    tex = cv2.copyMakeBorder(marker, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
    # Rays of every pixel -> where they hit the tag plane -> texture coordinates.
    u, v = np.meshgrid(np.arange(INTR.width), np.arange(INTR.height))
    rays = INTR.unproject(np.stack([u.ravel(), v.ravel()], 1).astype(np.float64))
    T_tag_cam = se3.inv(T_cam_tag)
    o = T_tag_cam[:3, 3]
    dirs = rays @ T_tag_cam[:3, :3].T
    t = -o[2] / dirs[:, 2]
    p = o + t[:, None] * dirs  # points on the tag plane, tag frame (x right, y up)
    scale = n / size
    mx = (p[:, 0] * scale + n / 2 + pad).astype(np.float32)
    my = (-p[:, 1] * scale + n / 2 + pad).astype(np.float32)
    bad = (t <= 0) | (rays[:, 2] < 0.2)
    mx[bad] = -1
    img = cv2.remap(tex, mx.reshape(u.shape), my.reshape(u.shape), cv2.INTER_AREA,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=128)
    return np.asarray(img, dtype=np.uint8)


def tilted_pose(p: tuple[float, float, float], tilt_deg: float = 25.0) -> np.ndarray:
    R = cv2.Rodrigues(np.array([np.radians(tilt_deg), 0.15, 0.0]))[0]
    # A tag facing the camera: its z axis towards the camera (camera z forward -> tag z = -cam z).
    R = R @ np.diag([1.0, -1.0, -1.0])
    return se3.make_T(R, np.array(p))


@pytest.mark.parametrize("p", [(0.0, 0.0, 0.5), (0.25, 0.1, 0.8), (-0.2, -0.15, 0.35)])
def test_table_tag_pose_through_the_fisheye_model(p: tuple[float, float, float]) -> None:
    T = tilted_pose(p)
    dets = detect_frame(draw_tag(13, 0.16, T), INTR, TagConfig())
    assert [d.tag_id for d in dets] == [13]
    err = np.linalg.norm(dets[0].T_cam_tag[:3, 3] - T[:3, 3])
    # One sharp, aliased synthetic frame (no lens blur): a single-frame bound; the accuracy target
    # (<= 5 mm at 0.3-1 m) is asserted over rendered sessions in test_session.py.
    assert err < 0.007, f"position error {err * 1e3:.1f} mm at {p}"
    assert float(se3.rotation_angle(dets[0].T_cam_tag[:3, :3], T[:3, :3])) < np.radians(5)
    assert dets[0].reproj_px < 1.0


def facing_camera(p: tuple[float, float, float]) -> np.ndarray:
    """A tag at ``p`` whose z axis points at the camera centre (as UMI's finger tags roughly do)."""
    z = -np.asarray(p) / np.linalg.norm(p)
    x = np.cross(np.array([0.0, -1.0, 0.0]), z)
    x /= np.linalg.norm(x)
    return se3.make_T(np.stack([x, np.cross(z, x), z], axis=1), np.asarray(p))


def test_finger_tag_pose_near_the_lens() -> None:
    T = facing_camera((0.06, 0.066, 0.072))
    dets = detect_frame(draw_tag(1, 0.016, T), INTR, TagConfig())
    assert [d.tag_id for d in dets] == [1]
    assert np.linalg.norm(dets[0].center_cam - T[:3, 3]) < 0.002


def test_ids_not_in_config_are_ignored_and_blank_frames_give_nothing() -> None:
    assert detect_frame(draw_tag(20, 0.16, tilted_pose((0, 0, 0.5))), INTR, TagConfig()) == []
    assert detect_frame(np.full((480, 640), 200, np.uint8), INTR, TagConfig()) == []


def test_wrong_dictionary_finds_nothing_and_unknown_dictionary_is_refused() -> None:
    img = draw_tag(13, 0.16, tilted_pose((0, 0, 0.5)))
    assert detect_frame(img, INTR, replace(TagConfig(), dictionary="DICT_6X6_50")) == []
    with pytest.raises(ValueError, match="unknown ArUco dictionary"):
        TagDetector(INTR, replace(TagConfig(), dictionary="DICT_NOPE"))
    with pytest.raises(ValueError, match="grayscale"):
        detect_frame(np.zeros((4, 4, 3), np.uint8), INTR, TagConfig())


def test_detections_table_schema_round_trip() -> None:
    T = tilted_pose((0.0, 0.0, 0.5))
    det = detect_frame(draw_tag(13, 0.16, T), INTR, TagConfig())[0]
    table = detections_table("s/v", [(7, det)])
    assert table.schema == TAG_DETECTIONS_SCHEMA
    row = table.to_pylist()[0]
    assert (row["video_id"], row["frame_idx"], row["tag_id"]) == ("s/v", 7, 13)
    assert row["c0x"] == pytest.approx(det.corners[0, 0], abs=1e-3)
    T_back = se3.poses_from_columns("tag", {k: np.array([row[k]]) for k in se3.pose_column_names("tag")})[0]
    assert np.allclose(T_back, det.T_cam_tag, atol=1e-9)
    assert detections_table("s/v", []).schema == TAG_DETECTIONS_SCHEMA
