"""The proxy: its resize anti-aliased and in the video range whatever the source's range; at most 30 frames a second
(a 59.94 fps recording's proxy holds its even frames), read back by the recording's frame numbers."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from umi_ops.datasets.frames import FramePool, VideoFrames
from umi_ops.ingest.proxy import ProxyWriter, proxy_step, shrink, work_size, work_stride
from umi_ops.slam.features import iter_frames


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


def test_a_59_94_fps_recording_gets_a_30_fps_proxy_of_its_even_frames(tmp_path: Path) -> None:
    fps = Fraction(60000, 1001)
    assert proxy_step(float(fps)) == 2 and proxy_step(30000 / 1001) == 1
    assert [work_stride(s, 2) for s in (1, 2, 3, 6)] == [2, 2, 4, 6] and work_stride(5, 1) == 5
    levels = [20 + 15 * k for k in range(12)]  # each frame of the recording its own brightness
    path = tmp_path / "GH010001.mp4"
    with ProxyWriter(path, 32, 24, fps, step=2) as proxy:
        grays = [proxy.add(_frame(np.full((48, 64), v)), gray=True) for v in levels]
    assert [g is not None for g in grays] == [k % 2 == 0 for k in range(12)]
    with av.open(str(path)) as c:
        assert c.streams.video[0].average_rate == Fraction(30000, 1001)
        got = [float(_gray(f).mean()) for f in c.decode(video=0)]
    assert len(got) == 6
    want = [float(_gray(shrink(_frame(np.full((48, 64), v)), 32, 24)).mean()) for v in levels[::2]]
    assert np.allclose(got, want, atol=1.5), (got, want)
    # readers count the recording's frames: frame 2k of the recording is the proxy's k-th
    assert [k for k, _ in iter_frames(path, 2, 2)] == [0, 2, 4, 6, 8, 10]
    assert [k for k, _ in iter_frames(path, 4, 2)] == [0, 4, 8]
    with pytest.raises(ValueError, match="multiple of step"):
        next(iter_frames(path, 3, 2))
    pool = FramePool({"v": path}, steps={"v": 2})
    try:
        np.testing.assert_array_equal(pool.get("v", 6), VideoFrames(path).get(3))
    finally:
        pool.close()
