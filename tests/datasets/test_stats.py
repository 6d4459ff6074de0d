"""Streaming statistics against numpy over the whole array."""

from __future__ import annotations

import numpy as np

from umi_ops.datasets.stats import ImageStats, RunningStats


def test_running_stats_over_batches_and_merges_equal_numpy() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, (1000, 4)) * [1, 10, 0.1, 1e3] + [0, 5, -1, 1e4]
    a, b = RunningStats((4,)), RunningStats((4,))
    for part in np.array_split(x[:600], 7):
        a.update(part)
    for part in np.array_split(x[600:], 3):
        b.update(part)
    a.merge(b)
    d = a.to_dict()
    np.testing.assert_allclose(d["mean"], x.mean(0), rtol=1e-12)
    np.testing.assert_allclose(d["std"], x.std(0), rtol=1e-10)
    np.testing.assert_array_equal(d["min"], x.min(0))
    np.testing.assert_array_equal(d["max"], x.max(0))
    assert d["count"] == [1000]
    for key, q in (("q01", 0.01), ("q10", 0.10), ("q50", 0.50), ("q90", 0.90), ("q99", 0.99)):
        np.testing.assert_allclose(d[key], np.quantile(x, q, axis=0), rtol=1e-12)


def test_image_stats_per_channel_in_unit_range() -> None:
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 256, (10, 8, 6, 3), dtype=np.uint8)
    frames[..., 2] //= 4
    s = ImageStats()
    s.update(frames[:4])
    other = ImageStats()
    other.update(frames[4:])
    s.merge(other)
    d = s.to_dict()
    f = frames.reshape(-1, 3) / 255.0
    np.testing.assert_allclose(np.array(d["mean"])[:, 0, 0], f.mean(0), rtol=1e-12)
    np.testing.assert_allclose(np.array(d["std"])[:, 0, 0], f.std(0), rtol=1e-9)
    np.testing.assert_allclose(np.array(d["max"])[:, 0, 0], f.max(0))
    assert np.array(d["mean"]).shape == (3, 1, 1)
    assert d["count"] == [10]
    for key, q in (("q01", 0.01), ("q10", 0.10), ("q50", 0.50), ("q90", 0.90), ("q99", 0.99)):
        assert np.array(d[key]).shape == (3, 1, 1)
        np.testing.assert_allclose(np.array(d[key])[:, 0, 0], np.quantile(f, q, axis=0), rtol=1e-12, atol=1e-15)
