"""Decoding streams: the memory content_features needs does not grow with the video's length."""

from __future__ import annotations

import tracemalloc
from pathlib import Path
from typing import Any

from umi_ops.ingest.roles import TagSampler, content_features


def _peak_bytes(path: Path, n_frames: int, sampler: TagSampler) -> tuple[int, int]:
    tracemalloc.start()
    try:
        f = content_features(path, fps=29.97, n_frames=n_frames, gyro_xyz=None, duration_s=n_frames / 29.97,
                             sampler=sampler)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert f.n_decoded == n_frames
    return peak, f.n_sampled


def test_memory_does_not_grow_with_length(write_clip: Any, tmp_path: Path) -> None:
    short = write_clip(tmp_path / "short.MP4", serial="C1", start_time_ns=10**18, n_frames=60)
    long = write_clip(tmp_path / "long.MP4", serial="C1", start_time_ns=10**18, n_frames=900)
    sampler = TagSampler()
    _peak_bytes(short, 60, sampler)  # warm up (codec and OpenCV buffers)
    peak_short, n_short = _peak_bytes(short, 60, sampler)
    peak_long, n_long = _peak_bytes(long, 900, sampler)
    assert n_long > n_short
    # 840 more frames: holding them (gray 160x120) would need 16 MB; a few kB of bookkeeping may grow.
    assert peak_long - peak_short < 256 * 1024, (peak_short, peak_long)
