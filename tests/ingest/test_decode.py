"""Ingest decodes a recording once, and leaves out the frames nothing needs: a frame the proxy does not keep that
the stream marks as non-reference (no other frame is predicted from it) is not decoded; every other frame's
pixels and number are as a full decode gives them."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest

from umi_ops.ingest.decode import Decoded, h264_is_reference, recording_frames
from umi_ops.ingest.proxy import ProxyWriter

FPS = Fraction(60000, 1001)


def _write(path: Path, n: int, x264: str, start: int = 0) -> None:
    """An H.264 MP4 of ``n`` frames (a bright square sliding over noise) at 59.94 fps, x264 options ``x264``."""
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 60, (96, 128), dtype=np.uint8)
    with av.open(str(path), "w", format="mp4") as c:
        s = c.add_stream("libx264", rate=FPS)
        s.width, s.height, s.pix_fmt = 128, 96, "yuv420p"
        s.options = {"x264-params": x264, "crf": "18", "threads": "1"}
        for k in range(start, start + n):
            img = noise.copy()
            img[30:60, 5 + 3 * k:35 + 3 * k] = 230
            f = av.VideoFrame.from_ndarray(np.repeat(img[..., None], 3, axis=2), format="rgb24")
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode(None):
            c.mux(p)


def _full(paths: list[Path]) -> list[np.ndarray]:
    out = []
    for p in paths:
        with av.open(str(p)) as c:
            out += [f.to_ndarray(format="gray") for f in c.decode(video=0)]
    return out


@pytest.mark.parametrize("x264", ["bframes=3:b-pyramid=normal", "bframes=3:b-pyramid=none", "bframes=0"])
def test_frames_left_out_are_non_reference_ones_the_proxy_does_not_keep(tmp_path: Path, x264: str) -> None:
    path = tmp_path / "GH010001.MP4"
    _write(path, 40, x264)
    full = _full([path])
    stats = Decoded()
    got = {i: f.to_ndarray(format="gray") for i, f in recording_frames([path], keep_every=2, stats=stats)}
    assert stats.frames == len(full) == 40 and stats.decoded + stats.skipped == 40
    assert set(range(0, 40, 2)) <= set(got)  # every frame a 30 fps proxy keeps
    for i, img in got.items():
        np.testing.assert_array_equal(img, full[i])  # the same pixels as a full decode, under the same number
    with av.open(str(path)) as c:
        packets = [p for p in c.demux(video=0) if p.size]
        refs = [h264_is_reference(memoryview(p)) for p in sorted(packets, key=lambda p: p.pts)]
    left_out = set(range(40)) - set(got)
    assert all(i % 2 and refs[i] is False for i in left_out)  # only odd, non-reference frames are left out
    if x264 == "bframes=3:b-pyramid=normal":  # x264's defaults: every odd frame is such a frame
        assert stats.skipped >= 15
    if x264 == "bframes=0":  # every frame is a reference: decoded frame by frame
        assert stats.skipped == 0 and all(refs)
    # keep_every 1 (no proxy, or a 29.97 fps one): every frame, in order
    assert [i for i, _ in recording_frames([path])] == list(range(40))


def test_chapters_continue_the_numbers_and_the_proxy_gets_its_frames(tmp_path: Path) -> None:
    paths = [tmp_path / "GH010001.MP4", tmp_path / "GH020001.MP4"]
    _write(paths[0], 24, "bframes=3", 0)
    _write(paths[1], 16, "bframes=3", 24)
    full = _full(paths)
    out = tmp_path / "proxy.mp4"
    with ProxyWriter(out, 64, 48, FPS, step=2) as proxy:
        for i, f in recording_frames(paths, keep_every=2):
            proxy.add(f, gray=False, index=i)
    assert proxy.n == 20 and proxy.seen >= 39
    with av.open(str(out)) as c:
        small = [f.to_ndarray(format="gray") for f in c.decode(video=0)]
    assert len(small) == 20

    def square_x(img: np.ndarray) -> float:
        cols = np.flatnonzero((img > 150).sum(axis=0) >= img.shape[0] // 8)
        return float(cols.mean() / img.shape[1])

    for k, img in enumerate(small):  # proxy frame k is the recording's frame 2k (the square moves 3 px a frame)
        assert square_x(img) == pytest.approx(square_x(full[2 * k]), abs=0.5 / 64)


def test_a_proxy_refuses_a_frame_it_should_have_kept_and_missed(tmp_path: Path) -> None:
    f = av.VideoFrame.from_ndarray(np.zeros((48, 64, 3), np.uint8), format="rgb24")
    with pytest.raises(ValueError, match="frame 4 given, but the proxy's frame 1"), \
            ProxyWriter(tmp_path / "p.mp4", 32, 24, FPS, step=2) as proxy:
        proxy.add(f, index=0)
        proxy.add(f, index=4)  # frame 2 never came
    assert not (tmp_path / "p.mp4").exists()
