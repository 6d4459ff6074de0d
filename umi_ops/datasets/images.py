"""Training images from raw fisheye frames: centre crop + resize, and UMI's mirror swap.

No undistortion (the UMI paper trains on the raw fisheye view). :class:`CropResize` crops the
centre of the frame to the output aspect ratio (the full height when the output is
narrower than the input, as UMI's ``get_image_transform`` does) and resizes with
``cv2.INTER_AREA``.

Mirror swap: UMI's gripper carries two side mirrors; their reflections appear, mirrored, at
the left and right edges of the frame. Swapping them (each region replaced by the other
region, flipped left-right) turns each mirror view into the un-mirrored view seen from the
other side, so the pair reads like a stereo view. Regions are given as polygons in UMI's
*canonical* image coordinates: ``(pixel - (W/2, H/2)) / H``, i.e. centred and in units of
the image height, which a centre crop to the full height followed by a resize leaves
unchanged. The defaults are UMI's HERO9 (2.7K, 2704x2028) mirror polygon and its left-right
reflection.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "HERO9_LEFT_MIRROR_PX",
    "HERO9_RESOLUTION",
    "CropResize",
    "canonical_mirror_polygons",
    "mirror_masks",
    "mirror_swap",
    "pixel_to_canonical",
    "polygon_mask",
]

Polygon = NDArray[np.float64]  # (K, 2) canonical (x, y)
Image = NDArray[np.uint8]  # (H, W, 3)

#: UMI's GoPro HERO9 2.7K frame size (W, H) that its mirror polygon is drawn on.
HERO9_RESOLUTION = (2704, 2028)
#: UMI's left-mirror polygon on that frame, pixel (x, y) vertices (from its cv_util; the right
#: mirror is its reflection about the vertical centre line).
HERO9_LEFT_MIRROR_PX = ((540, 1700), (680, 1450), (590, 1070), (290, 1130), (290, 1770), (550, 1770))


def pixel_to_canonical(pts_xy: Sequence[Sequence[float]] | NDArray[np.float64], width: int, height: int) -> Polygon:
    """Pixel (x, y) points on a ``width`` x ``height`` image -> canonical coordinates (K, 2)."""
    p = np.asarray(pts_xy, dtype=np.float64).reshape(-1, 2)
    return (p - np.array([width / 2.0, height / 2.0])) / float(height)


def canonical_mirror_polygons() -> tuple[Polygon, Polygon]:
    """UMI's (left, right) HERO9 mirror polygons in canonical coordinates."""
    left = pixel_to_canonical(HERO9_LEFT_MIRROR_PX, *HERO9_RESOLUTION)
    right = left * np.array([-1.0, 1.0])
    return left, right


def polygon_mask(polygon: Polygon | Sequence[Sequence[float]], height: int, width: int) -> NDArray[np.bool_]:
    """(H, W) bool mask of a canonical polygon drawn on a ``width`` x ``height`` image (clipped)."""
    c = np.asarray(polygon, dtype=np.float64).reshape(-1, 2)
    pts = np.round(c * height + np.array([width / 2.0, height / 2.0])).astype(np.int32)
    canvas = np.zeros((height, width), np.uint8)
    cv2.fillPoly(canvas, [pts], color=(1,), lineType=cv2.LINE_8)
    return canvas.astype(bool)


def mirror_masks(height: int, width: int, polygons: Sequence[Polygon | Sequence[Sequence[float]]] | None = None
                 ) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """(left, right) mirror masks (H, W) for an output image; ``polygons`` default to UMI's HERO9 ones.

    When the right polygon is the reflection of the left one (x negated), the right mask is the
    left mask flipped left-right, so the two match pixel for pixel."""
    left, right = canonical_mirror_polygons() if polygons is None else polygons
    lp, rp = np.asarray(left, dtype=np.float64), np.asarray(right, dtype=np.float64)
    ml = polygon_mask(lp, height, width)
    symmetric = lp.shape == rp.shape and np.allclose(rp, lp * np.array([-1.0, 1.0]))
    mr = ml[:, ::-1].copy() if symmetric else polygon_mask(rp, height, width)
    if not ml.any() or not mr.any():
        raise ValueError(f"a mirror polygon covers no pixel of a {width}x{height} image")
    if (ml & mr).any():
        raise ValueError("the two mirror regions overlap")
    return ml, mr


def _bbox(mask: NDArray[np.bool_]) -> tuple[slice, slice]:
    ys, xs = np.nonzero(mask)
    return slice(int(ys.min()), int(ys.max()) + 1), slice(int(xs.min()), int(xs.max()) + 1)


def mirror_swap(img: Image, left: NDArray[np.bool_], right: NDArray[np.bool_]) -> Image:
    """UMI's mirror swap: inside ``left``, the ``right`` region flipped left-right, and vice versa.

    Each region's bounding box is filled from the other region's bounding box, flipped
    horizontally (and resized when the two boxes differ in size); only pixels inside the
    masks change. For regions that are reflections of each other about the vertical centre
    line (UMI's), this is exactly UMI's ``img[mask] = img[:, ::-1][mask]``."""
    if left.shape != img.shape[:2] or right.shape != img.shape[:2]:
        raise ValueError(f"mirror masks {left.shape}, {right.shape} do not match the image {img.shape[:2]}")
    out = img.copy()
    if np.array_equal(right, left[:, ::-1]):
        both = left | right
        out[both] = img[:, ::-1][both]
        return out
    for dst, src in ((left, right), (right, left)):
        dy, dx = _bbox(dst)
        sy, sx = _bbox(src)
        patch = img[sy, sx][:, ::-1]
        h, w = dy.stop - dy.start, dx.stop - dx.start
        if patch.shape[:2] != (h, w):
            patch = np.asarray(cv2.resize(np.ascontiguousarray(patch), (w, h), interpolation=cv2.INTER_AREA),
                               dtype=np.uint8)
        region = out[dy, dx]
        m = dst[dy, dx]
        region[m] = patch[m]
    return out


class CropResize:
    """Centre crop of an ``in_w`` x ``in_h`` frame to the aspect ratio of ``out_w`` x ``out_h``, then
    an ``INTER_AREA`` resize. Frames are (H, W, 3) uint8 and stay in their channel order."""

    def __init__(self, in_w: int, in_h: int, out_w: int, out_h: int) -> None:
        if min(in_w, in_h, out_w, out_h) <= 0:
            raise ValueError(f"image sizes must be > 0, got {in_w}x{in_h} -> {out_w}x{out_h}")
        self.in_size = (in_w, in_h)
        self.out_size = (out_w, out_h)
        cw, ch = round(in_h * out_w / out_h), in_h  # full height, as UMI
        if cw > in_w:  # the output is wider than the input: full width instead
            cw, ch = in_w, round(in_w * out_h / out_w)
        x0, y0 = (in_w - cw) // 2, (in_h - ch) // 2
        self._rows = slice(y0, y0 + ch)
        self._cols = slice(x0, x0 + cw)

    def __call__(self, frame: Image) -> Image:
        if frame.shape[:2] != (self.in_size[1], self.in_size[0]):
            raise ValueError(f"frame of shape {frame.shape} does not match the expected {self.in_size[0]}x"
                             f"{self.in_size[1]}")
        crop = frame[self._rows, self._cols]
        if crop.shape[1::-1] == self.out_size:
            return np.ascontiguousarray(crop)
        return np.asarray(cv2.resize(crop, self.out_size, interpolation=cv2.INTER_AREA), dtype=np.uint8)


class ImagePrep:
    """Raw frame (H, W, 3) uint8 -> training image (out_h, out_w, 3) uint8: :class:`CropResize` for the frame's
    size, then the mirror swap when ``swap`` (with ``polygons``, default UMI's HERO9 mirrors). The dataset build
    and deployment share it, so a policy sees at run time what it was trained on."""

    def __init__(self, out_w: int, out_h: int, swap: bool = False,
                 polygons: Sequence[Polygon | Sequence[Sequence[float]]] | None = None) -> None:
        self.out = (out_w, out_h)
        self._transforms: dict[tuple[int, int], CropResize] = {}
        self._masks = (mirror_masks(out_h, out_w, None if polygons is None else
                                    [np.asarray(p, dtype=np.float64) for p in polygons]) if swap else None)

    def __call__(self, frame: Image) -> Image:
        h, w = frame.shape[:2]
        tf = self._transforms.get((w, h))
        if tf is None:
            tf = self._transforms[(w, h)] = CropResize(w, h, *self.out)
        img = tf(np.ascontiguousarray(frame, dtype=np.uint8))
        return mirror_swap(img, *self._masks) if self._masks is not None else img
