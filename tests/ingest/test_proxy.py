"""The proxy's resize: anti-aliased, in the video range whatever the source's range."""

from __future__ import annotations

import av
import cv2
import numpy as np

from umi_ops.ingest.proxy import shrink, work_size


def _frame(img: np.ndarray, fmt: str = "yuv420p") -> av.VideoFrame:
    rgb = np.repeat(img[..., None], 3, axis=2).astype(np.uint8)
    return av.VideoFrame.from_ndarray(rgb, format="rgb24").reformat(format=fmt)


def _gray(f: av.VideoFrame) -> np.ndarray:
    return f.to_ndarray(format="gray").astype(float)


def test_shrink_keeps_the_picture_in_the_video_range() -> None:
    yy, xx = np.mgrid[0:960, 0:1280]
    smooth = 40 + 150 * np.exp(-((xx - 500) ** 2 + (yy - 400) ** 2) / 2e4) + xx / 32  # a blob on a ramp
    src = _frame(smooth)
    w, h = work_size(src.width, src.height, 320)
    small = shrink(src, w, h)
    assert (small.width, small.height, small.format.name) == (320, 240, "yuv420p")
    ref = cv2.resize(smooth, (w, h), interpolation=cv2.INTER_AREA)
    assert np.abs(_gray(small) - ref).mean() < 1.5  # the picture, through YUV and back
    # a full-range source (a real GoPro's yuvj420p) gives the same picture, in the video range
    full = shrink(_frame(smooth, "yuvj420p"), w, h)
    assert full.format.name == "yuv420p"
    assert np.abs(_gray(full) - _gray(small)).mean() < 1.0


def test_shrink_does_not_alias() -> None:
    stripes = np.where(np.arange(1280) // 2 % 2 == 0, 30, 220)[None, :].repeat(960, axis=0)  # 4-px period
    src = _frame(stripes)
    point = _gray(src.reformat(width=320, height=240, interpolation="POINT"))
    assert abs(point.mean() - 125) > 50  # sampling every 4th pixel sees one phase of the stripes only
    small = _gray(shrink(src, 320, 240))
    assert abs(small.mean() - 125) < 5 and small.std() < 8  # four times smaller: the stripes average out to gray
