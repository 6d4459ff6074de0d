"""Unusable stretches inside a demonstration video, for testing SLAM's IMU bridging.

A person's demonstration sometimes holds a fraction of a second that no visual tracker
can use: the gripper nosed into a blank box side or wall, or a quick shake that smears the
whole view. :class:`Obscurer` turns the rendered frames of such a stretch into that view
by post-processing them; the motion itself (and so the ground truth and the IMU) is the
true, unchanged motion.

Both kinds keep this camera's own gripper as rendered (fingers, finger tags, housing and
mirror frames, found per frame from the geom-id render): it is rigid to the camera, so it
is neither hidden by a surface beyond the fingertips nor blurred by the camera's motion.
Everything else inside the image circle (the scene and both mirror views) is replaced:

- ``"blank"``: a nearly uniform matte card (one gray-white tone, a faint lighting
  gradient, the lens vignetting, about 1.5 gray levels of sensor noise, a slight
  frame-to-frame exposure flicker);
- ``"blur"``: the rendered scene smeared by a directional box blur a quarter of the image
  width long (160 px at 640x480) along the image motion of the camera (its rotation and
  translation at the frame time), Gaussian-softened by a sixth of that in every direction,
  so no feature survives (a violent shake during a long exposure).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

UNUSABLE_KINDS = ("blank", "blur")
UNUSABLE_MARGIN_S = 1.0  # a stretch starts and ends at least this far from the video's first/last frame
BLUR_LENGTH = 0.25  # box-blur length as a fraction of the image width

Image = NDArray[np.uint8]


def unusable_span(n_frames: int, fps: float, seconds: float, u: float) -> tuple[int, int] | None:
    """Frames ``[start, end)`` of a ``seconds`` long stretch, placed by ``u`` in [0, 1) around the middle.

    The stretch starts in the central half of the range that keeps it ``UNUSABLE_MARGIN_S``
    away from both ends; None when the video is too short for that.
    """
    n = max(1, round(seconds * fps))
    margin = int(np.ceil(UNUSABLE_MARGIN_S * fps))
    lo, hi = margin, n_frames - margin - n
    if hi < lo:
        return None
    mid, half = (lo + hi) / 2, (hi - lo) / 4
    start = int(np.clip(round(mid - half + 2 * half * u), lo, hi))
    return start, start + n


def image_motion_dir(R0: NDArray[np.float64], R1: NDArray[np.float64], p0: NDArray[np.float64],
                     p1: NDArray[np.float64], depth: float = 0.3) -> NDArray[np.float64]:
    """Image-centre motion (du, dv) of a camera moving from pose (R0, p0) to (R1, p1), world frame.

    Rotation: a camera turning by ``w`` (camera frame) moves the centre pixel by ``(-w_y, w_x)``;
    translation ``d`` (camera frame) by ``-(d_x, d_y) / depth``. Both in focal-length units.
    """
    from scipy.spatial.transform import Rotation

    w = Rotation.from_matrix(R0.T @ R1).as_rotvec()
    d = R0.T @ (p1 - p0)
    return np.array([-w[1] - d[0] / depth, w[0] - d[1] / depth])


def line_kernel(length: int, angle: float, soften: float) -> NDArray[np.float32]:
    """A normalized box-blur kernel ``length`` px long along ``angle`` (rad, image x towards y),
    Gaussian-softened by ``soften`` px (sigma) in every direction."""
    size = length + 2 * int(np.ceil(3 * soften)) + 2
    size += 1 - size % 2
    k = np.zeros((size, size), np.float32)
    c = (size - 1) / 2
    dx, dy = np.cos(angle) * (length - 1) / 2, np.sin(angle) * (length - 1) / 2
    shift = 4  # sub-pixel line end points
    p0 = (round((c - dx) * 2**shift), round((c - dy) * 2**shift))
    p1 = (round((c + dx) * 2**shift), round((c + dy) * 2**shift))
    cv2.line(k, p0, p1, 1.0, 1, cv2.LINE_AA, shift)
    if soften > 0:
        k = np.asarray(cv2.GaussianBlur(k, (0, 0), soften), np.float32)
    return k / k.sum()


@dataclass
class Obscurer:
    """Turns rendered frames into the unusable view of ``kind`` (see the module docstring)."""

    kind: str
    lens: NDArray[np.bool_]  # (H, W) inside the image circle
    mirror: NDArray[np.bool_]  # (H, W) mirror views
    vignette: NDArray[np.float32]  # (H, W) lens gain
    own_geoms: NDArray[np.bool_]  # (n_geom,) geoms of this camera's own gripper
    rng: np.random.Generator

    def __post_init__(self) -> None:
        if self.kind not in UNUSABLE_KINDS:
            raise ValueError(f"unusable kind must be one of {', '.join(UNUSABLE_KINDS)}, got {self.kind!r}")
        H, W = self.lens.shape
        r = self.rng
        # The card: one matte gray-white tone, a faint linear lighting gradient, the lens vignetting.
        tone = r.uniform(150, 215) * np.array([1.0, 1.0, 1.0]) + r.normal(0, 4, 3)
        yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
        a, b = r.uniform(-0.12, 0.12, 2)
        shade = 1.0 + a * (xx / W - 0.5) + b * (yy / H - 0.5)
        self._card = (shade * self.vignette)[..., None] * tone.astype(np.float32)[None, None, :]
        self._blur_len = max(9, round(BLUR_LENGTH * W))
        self._fallback_angle = float(r.uniform(0, np.pi))

    def keep_mask(self, geom_ids: NDArray[np.int32]) -> NDArray[np.bool_]:
        """Pixels showing this camera's own gripper directly (not through a mirror)."""
        ids = np.clip(geom_ids, 0, len(self.own_geoms) - 1)
        return (geom_ids >= 0) & self.own_geoms[ids] & ~self.mirror

    def apply(self, img: Image, geom_ids: NDArray[np.int32], motion: NDArray[np.float64]) -> Image:
        """The unusable version of rendered frame ``img`` ((H, W, 3) uint8); ``motion``: image motion (du, dv)."""
        keep = self.keep_mask(geom_ids)
        scene = self.lens & ~keep
        if self.kind == "blank":
            gain = 1.0 + 0.01 * self.rng.normal()
            noise = self.rng.normal(0.0, 1.5, img.shape).astype(np.float32)
            card = np.clip(self._card * gain + noise, 0, 255)
            out = img.copy()
            out[scene] = (card[scene] + 0.5).astype(np.uint8)
            return out
        angle = float(np.arctan2(motion[1], motion[0])) if np.hypot(*motion) > 1e-9 else self._fallback_angle
        k = line_kernel(self._blur_len, angle, soften=self._blur_len / 6)
        w = scene.astype(np.float32)
        num = cv2.filter2D(img.astype(np.float32) * w[..., None], -1, k, borderType=cv2.BORDER_CONSTANT)
        den = cv2.filter2D(w, -1, k, borderType=cv2.BORDER_CONSTANT)
        smeared = num / np.maximum(den, 1e-6)[..., None]
        out = img.copy()
        out[scene] = np.clip(smeared[scene] + 0.5, 0, 255).astype(np.uint8)
        return out
