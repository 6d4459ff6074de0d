"""The fisheye renderer is geometrically right: what it draws lands where the camera model projects it."""

from __future__ import annotations

import cv2
import mujoco
import numpy as np
import pytest

from umi_ops import se3
from umi_ops.camera.fisheye import UMI_HERO9_2_7K
from umi_ops.config import UmiHardware
from umi_ops.sim.gripper import GripperModel
from umi_ops.sim.render import FisheyeRenderer, build_maps, region_masks
from umi_ops.sim.tasks import get_task
from umi_ops.sim.world import VirtualWorld

HW = UmiHardware()


@pytest.fixture(scope="module")
def rig():
    # Mirrors off: they would hide the low periphery where these poses put the tag; the
    # cube-face geometry is what is under test here (mirrors have their own tests below).
    gm = GripperModel(mirrors_enabled=False)
    intr = UMI_HERO9_2_7K.scaled(640, 480)
    world = VirtualWorld(get_task("cup_arrangement"), 1, HW.tags, gm, seed=0, face_size=400)
    world.reset(get_task("cup_arrangement").rest_poses())
    r = FisheyeRenderer(world.model, 0, intr, gm, 400, np.radians(77.5))
    yield world, r, intr, gm
    r.close()


def _detect(img: np.ndarray) -> dict[int, np.ndarray]:
    det = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), cv2.aruco.DetectorParameters()
    )
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    corners, ids, _ = det.detectMarkers(gray)
    out = {}
    for c, i in zip(corners, [] if ids is None else ids.ravel(), strict=False):
        c = c.reshape(-1, 1, 2).astype(np.float32)
        cv2.cornerSubPix(gray, c, (3, 3), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01))
        out[int(i)] = c.reshape(4, 2)
    return out


def _tag_corners_world(size: float) -> np.ndarray:
    h = size / 2  # ArUco order: top-left, top-right, bottom-right, bottom-left, tag frame x right, y up
    return np.array([[-h, h, 0.0002], [h, h, 0.0002], [h, -h, 0.0002], [-h, -h, 0.0002]])


@pytest.mark.parametrize(
    "eye,target",
    [
        ((0.0, -0.35, 0.3), (0.0, 0.0, 0.0)),  # tag near the image centre (front face)
        ((0.35, -0.3, 0.25), (0.45, 0.35, 0.0)),  # tag far to the left (side face, ~55 deg off axis)
        ((0.08, -0.32, 0.15), (0.45, 0.18, -0.11)),  # tag across the front/left face seam (x = -z)
    ],
)
def test_table_tag_lands_where_the_model_projects_it(rig, eye, target) -> None:
    world, r, intr, _ = rig
    T_world_cam = se3.look_at(np.array(eye), np.array(target))
    world.set_gripper(0, T_world_cam, 0.06)
    mujoco.mj_forward(world.model, world.data)
    found = _detect(r.render(world.data))
    assert HW.tags.table_tag_id in found, f"table tag not detected from {eye}"
    pts_cam = se3.transform_points(se3.inv(T_world_cam), _tag_corners_world(HW.tags.table_tag_size))
    err = np.linalg.norm(found[HW.tags.table_tag_id] - intr.project(pts_cam), axis=1)
    assert err.max() < 1.0, f"corner errors {err} px"


def test_finger_tags_visible_at_the_bottom_and_placed_as_designed(rig) -> None:
    world, r, intr, gm = rig
    T_world_cam = se3.look_at(np.array([0.0, -0.3, 0.25]), np.array([0.0, 0.1, 0.0]))
    for width in (0.02, 0.07):
        world.set_gripper(0, T_world_cam, width)
        mujoco.mj_forward(world.model, world.data)
        found = _detect(r.render(world.data))
        for side, tag_id in zip((-1, 1), HW.tags.finger_tag_ids[0], strict=True):
            assert tag_id in found, f"finger tag {tag_id} not detected at width {width}"
            centre = found[tag_id].mean(axis=0)
            expect = intr.project(gm.finger_tag_center(side, width)[None])[0]
            assert np.linalg.norm(centre - expect) < 1.5
            assert centre[1] > 0.6 * intr.height  # bottom of the image, as on a real UMI gripper


def test_mirror_masks_sit_low_left_and_right() -> None:
    intr = UMI_HERO9_2_7K.scaled(320, 240)
    maps = build_maps(intr, GripperModel(), 200, np.radians(77.5))
    mirror = region_masks(maps)["mirror"] > 0
    ys, xs = np.nonzero(mirror)
    assert mirror.sum() > 0.005 * mirror.size
    assert ys.min() > intr.height * 0.45
    assert (xs < intr.width * 0.3).any() and (xs > intr.width * 0.7).any()
    assert not ((xs > intr.width * 0.35) & (xs < intr.width * 0.65)).any()
    none = build_maps(intr, GripperModel(mirrors_enabled=False), 200, np.radians(77.5))
    assert not (region_masks(none)["mirror"] > 0).any()


def test_mirror_camera_is_the_reflected_lens() -> None:
    from umi_ops.sim.scene import mirror_camera

    for m in GripperModel().mirrors:
        mc = mirror_camera(m)
        c = np.asarray(m.center)
        targets = c + 0.8 * (m.corners() - c)  # well inside the mirror
        rays = targets / np.linalg.norm(targets, axis=1, keepdims=True)
        hit, pts = m.hit(rays)
        assert hit.all()
        refl = m.reflect_dir(rays)
        # The virtual camera sits on the reflected rays extended backwards through the hit points.
        to_cam = mc.position - pts
        cross = np.linalg.norm(np.cross(to_cam, -refl), axis=1)
        assert np.all(cross < 1e-9)
