"""Crop/resize and UMI's mirror swap on synthetic images."""

from __future__ import annotations

import numpy as np
import pytest

from umi_ops.datasets.images import (
    HERO9_LEFT_MIRROR_PX,
    HERO9_RESOLUTION,
    CropResize,
    canonical_mirror_polygons,
    mirror_masks,
    mirror_swap,
    polygon_mask,
)


def _random_image(h: int, w: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def test_crop_resize_takes_the_centre_at_full_height() -> None:
    img = np.zeros((120, 160, 3), np.uint8)
    img[:, :20] = 255  # outside the 120x120 centre crop
    img[:, 140:] = 255
    img[:, 20:140, 1] = np.arange(120, dtype=np.uint8)[None, :]
    out = CropResize(160, 120, 120, 120)(img)
    assert out.shape == (120, 120, 3)
    assert out[..., 0].max() == 0  # the side bands were cropped away
    np.testing.assert_array_equal(out[0, :, 1], np.arange(120))
    assert CropResize(160, 120, 224, 224)(img).shape == (224, 224, 3)
    wide = CropResize(160, 120, 320, 120)(img)  # wider than the input: full width, centre rows
    assert wide.shape == (120, 320, 3)
    with pytest.raises(ValueError, match="does not match"):
        CropResize(160, 120, 96, 96)(np.zeros((100, 160, 3), np.uint8))


def test_default_mirror_polygons_are_umi_hero9_and_mirror_each_other() -> None:
    left, right = canonical_mirror_polygons()
    w, h = HERO9_RESOLUTION
    np.testing.assert_allclose(left * h + [w / 2, h / 2], np.array(HERO9_LEFT_MIRROR_PX, float))
    np.testing.assert_allclose(right[:, 0], -left[:, 0])
    ml, mr = mirror_masks(224, 224)
    np.testing.assert_array_equal(mr, ml[:, ::-1])
    ys, xs = np.nonzero(ml)
    assert xs.max() < 224 * 0.2 and ys.min() > 224 * 0.5  # low on the left edge, as UMI's mirror
    # Canonical coordinates do not change under a full-height centre crop + resize.
    full = polygon_mask(left, 2028, 2704)
    assert full.any() and np.nonzero(full)[1].max() < 700


def test_mirror_swap_flips_each_region_into_the_other() -> None:
    img = _random_image(96, 128)
    ml, mr = mirror_masks(96, 128)
    out = mirror_swap(img, ml, mr)
    flipped = img[:, ::-1]
    np.testing.assert_array_equal(out[ml], flipped[ml])  # left region = right region, flipped
    np.testing.assert_array_equal(out[mr], flipped[mr])
    outside = ~(ml | mr)
    np.testing.assert_array_equal(out[outside], img[outside])
    np.testing.assert_array_equal(mirror_swap(out, ml, mr), img)  # an involution for symmetric regions
    assert not np.array_equal(out, img)


def test_mirror_swap_of_asymmetric_boxes() -> None:
    img = _random_image(40, 60, seed=1)
    ml = np.zeros((40, 60), bool)
    mr = np.zeros((40, 60), bool)
    ml[10:20, 2:12] = True
    mr[5:15, 40:50] = True  # same size, different rows
    out = mirror_swap(img, ml, mr)
    np.testing.assert_array_equal(out[10:20, 2:12], img[5:15, 40:50][:, ::-1])
    np.testing.assert_array_equal(out[5:15, 40:50], img[10:20, 2:12][:, ::-1])
    keep = ~(ml | mr)
    np.testing.assert_array_equal(out[keep], img[keep])


def test_mirror_masks_refuse_polygons_off_the_image() -> None:
    off = np.array([[5.0, 5.0], [6.0, 5.0], [6.0, 6.0]])
    with pytest.raises(ValueError, match="covers no pixel"):
        mirror_masks(64, 64, [off, off * [-1, 1]])
