"""Image features shared by mapping and localization: OpenCV SIFT as RootSIFT bytes.

OpenCV's SIFT is about six times faster than COLMAP's CPU SIFT on this machine (50 ms
against 300 ms per 640x480 frame), so both the map and the localizer use it; the map's
keypoints and descriptors are written into the COLMAP database by hand, and COLMAP does
the matching, verification and SfM. Descriptors are RootSIFT scaled to bytes the way
COLMAP stores its own (``L1_ROOT`` normalization, times 512), so COLMAP's matcher
thresholds keep their meaning.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import av
import cv2
import numpy as np
from numpy.typing import NDArray

from umi_ops.camera.fisheye import FisheyeIntrinsics
from umi_ops.markers.detect import iter_gray_frames
from umi_ops.numeric import rate_stride

__all__ = ["Features", "SiftExtractor", "frame_stride", "image_mask", "iter_frames", "learn_static_mask"]

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]


@dataclass(frozen=True)
class Features:
    """``xy`` (N,2) px, ``scale_ori`` (N,2) (size px, angle rad), ``desc`` (N,128) uint8."""

    xy: F32
    scale_ori: F32
    desc: U8

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    @property
    def colmap_keypoints(self) -> F32:
        """(N,4) ``x, y, scale, orientation`` with COLMAP's pixel-centre convention (+0.5)."""
        return np.column_stack([self.xy + 0.5, self.scale_ori]).astype(np.float32)


def root_sift_bytes(desc: NDArray[np.float32]) -> U8:
    d = np.asarray(desc, dtype=np.float32)
    d = d / np.maximum(d.sum(axis=1, keepdims=True), 1e-9)
    return np.clip(np.round(np.sqrt(d) * 512.0), 0, 255).astype(np.uint8)


class SiftExtractor:
    """SIFT keypoints inside ``mask`` (255 = usable), strongest first, at most ``max_features``."""

    def __init__(self, mask: U8 | None, max_features: int = 2000, contrast: float = 0.015) -> None:
        self.mask = mask
        self.max_features = max_features
        self.contrast = contrast
        self._sift = cv2.SIFT_create(nfeatures=max_features, contrastThreshold=contrast)  # type: ignore[attr-defined]

    def copy(self) -> SiftExtractor:
        """An extractor with the same settings and its own OpenCV object (one per thread)."""
        return SiftExtractor(self.mask, self.max_features, self.contrast)

    def __call__(self, gray: U8) -> Features:
        kps, desc = self._sift.detectAndCompute(gray, self.mask)
        if not kps:
            return Features(np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32), np.zeros((0, 128), np.uint8))
        xy = np.array([k.pt for k in kps], dtype=np.float32)
        so = np.array([(k.size, np.deg2rad(k.angle)) for k in kps], dtype=np.float32)
        return Features(xy, so, root_sift_bytes(desc))


def image_mask(intr: FisheyeIntrinsics, excluded: U8 | None = None, max_theta_deg: float = 80.0) -> U8:
    """Where features may be taken (255): inside the fisheye image circle (``max_theta_deg``
    off axis) and outside ``excluded`` (UMI's ``slam_mask.png`` convention: gripper and
    mirrors drawn white on black; any size, resized to the image)."""
    h, w = intr.height, intr.width
    uv = np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1).reshape(-1, 2).astype(np.float64)
    rays = intr.unproject(uv)
    theta = np.degrees(np.arccos(np.clip(rays[:, 2] / np.linalg.norm(rays, axis=1), -1, 1)))
    m = (theta < max_theta_deg).reshape(h, w).astype(np.uint8) * 255
    if excluded is not None:
        if excluded.shape != (h, w):
            excluded = np.asarray(cv2.resize(excluded, (w, h), interpolation=cv2.INTER_NEAREST), dtype=np.uint8)
        m = np.where(excluded > 127, 0, m).astype(np.uint8)
    return m


def iter_frames(path: Path | str, stride: int = 1, step: int = 1) -> Iterator[tuple[int, U8]]:
    """``(frame_idx, gray)`` of every ``stride``-th frame of a recording read from the video at ``path``, which holds
    every ``step``-th frame of it (a proxy: :func:`umi_ops.ingest.proxy.work_step`); ``stride`` and ``frame_idx``
    count the recording's frames, and ``stride`` is a multiple of ``step``."""
    if stride < 1 or step < 1 or stride % step:
        raise ValueError(f"stride must be a positive multiple of step, got stride {stride}, step {step}")
    for i, gray in enumerate(iter_gray_frames(Path(path), stride // step)):
        yield i * stride, gray


def frame_stride(path: Path | str, max_fps: float) -> int:
    """The stride that brings the video at ``path`` down to at most about ``max_fps`` frames a second
    (1 for a 29.97 fps video and ``max_fps`` 30, 2 at 59.94 fps)."""
    with av.open(str(path)) as container:
        rate = container.streams.video[0].average_rate
    return rate_stride(float(rate) if rate else 0.0, max_fps)


def learn_static_mask(paths: list[Path], shape: tuple[int, int], every: int = 30, gap: int = 3,
                      max_flow_px: float = 0.3) -> U8:
    """An exclusion mask (255 = ignore, UMI's ``slam_mask`` convention) for a camera without
    one: the pixels that do not move while the world does (the gripper, rigid to the camera).

    Dense optical flow (Farneback, half resolution) between frame ``k`` and ``k + gap`` every
    ``every`` frames of ``paths``; a pixel whose median flow stays under ``max_flow_px`` (at half
    resolution) is static. Only pairs in which the world moves count (the flow's 75th percentile
    at least ``4 * max_flow_px``): a still camera, or a lens covered by a finger, shows no flow
    anywhere and says nothing about which pixels are rigid to the camera (counted, such pairs made
    a whole scene's pixels "static"). Closed and dilated by a few pixels. Mirrors reflect the
    moving world and are not found this way."""
    h, w = shape
    hw = (max(w // 2, 1), max(h // 2, 1))
    mags: list[NDArray[np.float32]] = []
    for path in paths:
        prev: U8 | None = None
        for k, gray in iter_frames(path):
            if k % every == 0:
                prev = np.asarray(cv2.resize(gray, hw, interpolation=cv2.INTER_AREA), dtype=np.uint8)
            elif k % every == gap and prev is not None:
                cur = cv2.resize(gray, hw, interpolation=cv2.INTER_AREA)
                flow = cv2.calcOpticalFlowFarneback(prev, cur, None, 0.5, 3, 15, 3, 5, 1.2, 0)
                mag = np.linalg.norm(flow, axis=2).astype(np.float32)
                if float(np.percentile(mag, 75)) >= 4 * max_flow_px:
                    mags.append(mag)
    if len(mags) < 5:
        return np.zeros((h, w), np.uint8)
    static = (np.median(np.array(mags), axis=0) < max_flow_px).astype(np.uint8) * 255
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    static = np.asarray(cv2.dilate(cv2.morphologyEx(static, cv2.MORPH_CLOSE, kernel), kernel), dtype=np.uint8)
    return np.asarray(cv2.resize(static, (w, h), interpolation=cv2.INTER_NEAREST), dtype=np.uint8)
