"""Fisheye rendering of the virtual gripper's camera from MuJoCo pinhole views.

Five cube-face renders (front, left, right, up, down; 92-degree pinholes at the lens
centre) and one render per side mirror (the lens reflected across the mirror plane) are
stacked into one atlas; a single precomputed ``cv2.remap`` turns the atlas into the
fisheye image of :class:`~umi_ops.camera.fisheye.FisheyeIntrinsics`. Mirror pixels (rays
that hit a mirror's front face) look up the mirror camera along the reflected ray, so
the mirror image is mirrored exactly as a real mirror shows it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Self

os.environ.setdefault("MUJOCO_GL", "osmesa")

import cv2
import mujoco
import numpy as np
from numpy.typing import NDArray

from umi_ops.camera.fisheye import FisheyeIntrinsics
from umi_ops.sim.gripper import GROUP_HOUSING, GROUP_MIRROR, GripperModel
from umi_ops.sim.scene import FACE_FOVY_DEG, FACES, face_camera_name, mirror_camera, mirror_camera_name

Image = NDArray[np.uint8]


@dataclass(frozen=True)
class FisheyeMaps:
    map_x: NDArray[np.float32]  # (H, W) atlas column per output pixel, -1 outside the lens circle
    map_y: NDArray[np.float32]  # (H, W) atlas row per output pixel
    source: NDArray[np.int8]  # (H, W) index into ``views`` (-1 outside the circle)
    views: tuple[str, ...]  # "front", ..., "mirror0", "mirror1"
    vignette: NDArray[np.float32]  # (H, W) gain in [0, 1]


def mirror_render_size(face_size: int) -> int:
    """Mirror views cover a few percent of the image: a third of a face's pixels per side is plenty."""
    return max(48, int(np.ceil(face_size / 3 / 8) * 8))


def build_maps(
    intr: FisheyeIntrinsics, gripper: GripperModel, face_size: int, theta_max: float
) -> FisheyeMaps:
    """Precompute the atlas lookup for every output pixel (about 0.3 s at 640x480)."""
    H, W = intr.height, intr.width
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    uv = np.stack([uu.ravel(), vv.ravel()], axis=1)
    rays = intr.unproject(uv)  # (H*W, 3) camera frame
    theta = np.arccos(np.clip(rays[:, 2], -1, 1))
    # Pixels outside the model's invertible range map to their own ray only if still inside the circle.
    r_px = np.hypot((uv[:, 0] - intr.cx) / intr.fx, (uv[:, 1] - intr.cy) / intr.fy)
    inside = (theta <= theta_max) & (r_px <= float(intr.theta_d(np.array(theta_max))))
    views = list(FACES)
    F = (face_size / 2) / np.tan(np.radians(FACE_FOVY_DEG) / 2)
    c = (face_size - 1) / 2
    map_x = np.full(len(rays), -1.0)
    map_y = np.full(len(rays), -1.0)
    source = np.full(len(rays), -1, dtype=np.int8)
    axes = np.stack([FACES[f][:, 2] for f in views])  # (5,3) face optical axes
    best = np.argmax(rays @ axes.T, axis=1)
    for k, face in enumerate(views):
        sel = inside & (best == k)
        p = rays[sel] @ FACES[face]  # in the face's OpenCV frame
        map_x[sel] = F * p[:, 0] / p[:, 2] + c
        map_y[sel] = F * p[:, 1] / p[:, 2] + c + k * face_size
        source[sel] = k
    for m, mirror in enumerate(gripper.mirrors):
        hit, _ = mirror.hit(rays)
        sel = inside & hit
        mc = mirror_camera(mirror)
        ms = mirror_render_size(face_size)
        Fm = (ms / 2) / np.tan(np.radians(mc.fovy_deg) / 2)
        cm = (ms - 1) / 2
        p = mirror.reflect_dir(rays[sel]) @ mc.R
        k = len(views)
        map_x[sel] = Fm * p[:, 0] / p[:, 2] + cm
        map_y[sel] = Fm * p[:, 1] / p[:, 2] + cm + k * face_size
        source[sel] = k
        views.append(f"mirror{m}")
    # Lens vignetting: a smooth fall-off towards the image circle, as a real fisheye shows.
    edge = np.clip(theta / theta_max, 0, 1)
    vignette = np.where(inside, 1.0 - 0.35 * edge**4, 0.0)
    return FisheyeMaps(
        map_x=map_x.reshape(H, W).astype(np.float32),
        map_y=map_y.reshape(H, W).astype(np.float32),
        source=source.reshape(H, W),
        views=tuple(views),
        vignette=vignette.reshape(H, W).astype(np.float32),
    )


class FisheyeRenderer:
    """Renders gripper ``gripper_index``'s fisheye camera image from the current ``MjData``."""

    def __init__(
        self,
        model: mujoco.MjModel,
        gripper_index: int,
        intr: FisheyeIntrinsics,
        gripper: GripperModel,
        face_size: int,
        theta_max: float,
    ) -> None:
        self.model = model
        self.intr = intr
        self.face_size = face_size
        self.maps = build_maps(intr, gripper, face_size, theta_max)
        self._renderer = mujoco.Renderer(model, face_size, face_size)
        self._mirror_size = mirror_render_size(face_size)
        self._mirror_renderer = (
            mujoco.Renderer(model, self._mirror_size, self._mirror_size) if gripper.mirrors else None
        )
        self._cams = [face_camera_name(gripper_index, f) for f in FACES] + [
            mirror_camera_name(gripper_index, k) for k in range(len(gripper.mirrors))
        ]
        self._atlas = np.zeros((face_size * len(self._cams), face_size, 3), dtype=np.uint8)
        self._opt_face = mujoco.MjvOption()
        self._opt_mirror = mujoco.MjvOption()
        self._opt_mirror.geomgroup[GROUP_MIRROR] = 0
        self._opt_mirror.geomgroup[GROUP_HOUSING] = 0
        self._n_faces = len(FACES)
        self._vignette = self.maps.vignette[..., None]
        self._closed = False

    def render(self, data: mujoco.MjData) -> Image:
        """(H, W, 3) uint8 RGB fisheye image."""
        s, ms = self.face_size, self._mirror_size
        for k, cam in enumerate(self._cams):
            if k < self._n_faces:
                self._renderer.update_scene(data, camera=cam, scene_option=self._opt_face)
                self._renderer.render(out=self._atlas[k * s : (k + 1) * s])
            else:
                assert self._mirror_renderer is not None
                self._mirror_renderer.update_scene(data, camera=cam, scene_option=self._opt_mirror)
                self._mirror_renderer.render(out=self._atlas[k * s : k * s + ms, :ms])
        img = cv2.remap(
            self._atlas, self.maps.map_x, self.maps.map_y, cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0),
        )
        # Lens softness (a real GoPro image is not pixel-sharp) also hides the renders' aliasing.
        img = cv2.GaussianBlur(img, (3, 3), 0.6)
        return (img * self._vignette).astype(np.uint8)

    def render_geom_ids(self, data: mujoco.MjData) -> NDArray[np.int32]:
        """(H, W) id of the geom each fisheye pixel sees directly (-1: none or outside the lens).

        Mirror pixels report the mirror geom itself (the view through it is not followed).
        """
        s = self.face_size
        atlas = np.full((s * self._n_faces, s), -1, dtype=np.int32)
        self._renderer.enable_segmentation_rendering()
        try:
            for k, cam in enumerate(self._cams[: self._n_faces]):
                self._renderer.update_scene(data, camera=cam, scene_option=self._opt_face)
                seg = self._renderer.render()
                atlas[k * s : (k + 1) * s] = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
        finally:
            self._renderer.disable_segmentation_rendering()
        remapped = cv2.remap(atlas.astype(np.float32), self.maps.map_x, self.maps.map_y, cv2.INTER_NEAREST,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=-1)
        ids: NDArray[np.int32] = np.asarray(remapped).astype(np.int32)
        mirror = np.isin(self.maps.source, [i for i, v in enumerate(self.maps.views) if v.startswith("mirror")])
        ids[(self.maps.source < 0)] = -1
        ids[mirror & (ids < 0)] = -1
        return ids

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._renderer.close()
        if self._mirror_renderer is not None:
            self._mirror_renderer.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def region_masks(maps: FisheyeMaps) -> dict[str, Image]:
    """UMI-layout masks (255 = region): ``mirror`` pixels, ``lens`` circle."""
    mirror = np.isin(maps.source, [i for i, v in enumerate(maps.views) if v.startswith("mirror")])
    return {
        "mirror": (mirror * 255).astype(np.uint8),
        "lens": ((maps.source >= 0) * 255).astype(np.uint8),
    }
