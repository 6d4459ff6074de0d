"""Streaming normalization statistics: min, max, mean, std, count and quantiles per component.

Vectors: batches are folded in with the parallel form of Welford's update (Chan et al.), so
a dataset's statistics come out of one pass over its episodes without holding them. Images:
per channel over all pixels, in [0, 1], from exact 256-bin histograms, reported with
LeRobot's image stat shape (3, 1, 1); ``count`` is the number of samples (frames), as
LeRobot counts them.

Quantiles (LeRobot's ``q01, q10, q50, q90, q99``, which quantile normalization needs) are exact:
numpy's default (linear) quantile of every sample seen, for images computed from the histograms.
Vectors keep their samples for them (8 bytes per component per frame).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["QUANTILES", "ImageStats", "RunningStats", "quantile_key"]

#: LeRobot's default quantiles (``lerobot.datasets.compute_stats.DEFAULT_QUANTILES``).
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)


def quantile_key(q: float) -> str:
    """LeRobot's name of quantile ``q``: 0.01 -> ``q01``, 0.5 -> ``q50``."""
    return f"q{round(q * 100):02d}"


class RunningStats:
    """Statistics of a stream of samples of shape ``shape`` (float64 accumulators)."""

    def __init__(self, shape: tuple[int, ...]) -> None:
        self.shape = shape
        self.n = 0
        self.mean = np.zeros(shape)
        self.m2 = np.zeros(shape)  # sum of squared deviations from the mean
        self.min = np.full(shape, np.inf)
        self.max = np.full(shape, -np.inf)
        self._values: list[NDArray[np.float64]] = []  # the samples, for exact quantiles

    def _fold(self, n: int, mean: NDArray[np.float64], m2: NDArray[np.float64],
              lo: NDArray[np.float64], hi: NDArray[np.float64]) -> None:
        if n == 0:
            return
        total = self.n + n
        delta = mean - self.mean
        self.mean = self.mean + delta * (n / total)
        self.m2 = self.m2 + m2 + delta**2 * (self.n * n / total)
        self.n = total
        self.min = np.minimum(self.min, lo)
        self.max = np.maximum(self.max, hi)

    def update(self, x: NDArray[Any]) -> None:
        """Fold in samples ``x`` of shape (N, *shape)."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, *self.shape)
        if not len(x):
            return
        m = x.mean(axis=0)
        self._fold(len(x), m, ((x - m) ** 2).sum(axis=0), x.min(axis=0), x.max(axis=0))
        self._values.append(x.copy())

    def merge(self, other: RunningStats) -> None:
        if other.shape != self.shape:
            raise ValueError(f"cannot merge statistics of shape {other.shape} into {self.shape}")
        self._fold(other.n, other.mean, other.m2, other.min, other.max)
        self._values.extend(other._values)

    def quantiles(self, qs: tuple[float, ...] = QUANTILES) -> dict[str, NDArray[np.float64]]:
        """``{"q01": ..., ...}``: numpy's linear quantiles of every sample, each of ``shape``."""
        if not self.n:
            raise ValueError("no samples")
        x = np.concatenate(self._values, axis=0)
        self._values = [x]
        return {quantile_key(q): v for q, v in zip(qs, np.quantile(x, qs, axis=0), strict=True)}

    @property
    def std(self) -> NDArray[np.float64]:
        return np.sqrt(self.m2 / self.n) if self.n else np.zeros(self.shape)

    def to_dict(self, count: int | None = None) -> dict[str, list[Any]]:
        """LeRobot's per-feature layout: ``min, max, mean, std`` (lists of ``shape``) and ``count`` ([n])."""
        if not self.n:
            raise ValueError("no samples")
        return {"min": self.min.tolist(), "max": self.max.tolist(), "mean": self.mean.tolist(),
                "std": self.std.tolist(), "count": [int(self.n if count is None else count)],
                **{k: v.tolist() for k, v in self.quantiles().items()}}


class ImageStats:
    """Per-channel statistics of (..., H, W, C) uint8 frames, scaled to [0, 1].

    Kept as exact per-channel histograms of the 256 pixel values (OpenCV's ``calcHist``), from
    which min, max, mean and std follow without rounding error."""

    def __init__(self, channels: int = 3) -> None:
        self.hist = np.zeros((channels, 256), np.int64)
        self.frames = 0

    def update(self, frames: NDArray[np.uint8]) -> None:
        f = np.ascontiguousarray(frames, dtype=np.uint8)
        if not f.size:
            return
        _, w, c = f.shape[-3:]
        if c != self.hist.shape[0]:
            raise ValueError(f"expected {self.hist.shape[0]} channels, got frames of shape {f.shape}")
        flat = f.reshape(-1, w, c)  # one tall image: calcHist's float32 counts stay exact below 2**24 per bin
        for k in range(0, flat.shape[0], max(1, (1 << 23) // w)):
            part = flat[k:k + max(1, (1 << 23) // w)]
            for ch in range(c):
                self.hist[ch] += cv2.calcHist([part], [ch], None, [256], [0, 256]).reshape(-1).astype(np.int64)
        self.frames += int(np.prod(f.shape[:-3])) if f.ndim >= 4 else 1

    def merge(self, other: ImageStats) -> None:
        self.hist += other.hist
        self.frames += other.frames

    def quantiles(self, qs: tuple[float, ...] = QUANTILES) -> dict[str, NDArray[np.float64]]:
        """``{"q01": (C,), ...}`` in [0, 1]: numpy's linear quantile of every pixel value, per channel, read off
        the histograms (the order statistics either side of each quantile's position, interpolated)."""
        n = self.hist.sum(axis=1)
        if not n.all():
            raise ValueError("no samples")
        cum = np.cumsum(self.hist, axis=1)  # (C, 256): number of pixels <= value
        out: dict[str, NDArray[np.float64]] = {}
        for q in qs:
            vals = []
            for c in range(len(n)):
                h = (int(n[c]) - 1) * q  # position in the sorted pixels
                lo, hi = int(np.floor(h)), int(np.ceil(h))
                v_lo, v_hi = (int(np.searchsorted(cum[c], k, side="right")) for k in (lo, hi))
                vals.append((v_lo + (h - lo) * (v_hi - v_lo)) / 255.0)
            out[quantile_key(q)] = np.array(vals)
        return out

    def to_dict(self) -> dict[str, list[Any]]:
        """LeRobot's image layout: ``min, max, mean, std`` and the quantiles of shape (C, 1, 1) in [0, 1],
        ``count`` = [frames]."""
        n = self.hist.sum(axis=1)
        if not n.all():
            raise ValueError("no samples")
        v = np.arange(256) / 255.0
        mean = self.hist @ v / n
        var = (self.hist * (v[None, :] - mean[:, None]) ** 2).sum(axis=1) / n
        nz = self.hist > 0
        lo = np.array([v[np.flatnonzero(r)[0]] for r in nz])
        hi = np.array([v[np.flatnonzero(r)[-1]] for r in nz])
        named = [("min", lo), ("max", hi), ("mean", mean), ("std", np.sqrt(var)), *self.quantiles().items()]
        return {k: [[[float(x)]] for x in a] for k, a in named} | {"count": [self.frames]}
