"""Streaming normalization statistics: min, max, mean, std, count per component.

Batches are folded in with the parallel form of Welford's update (Chan et al.), so a
dataset's statistics come out of one pass over its episodes without holding them. Images
are summarised per channel over all pixels, in [0, 1], and reported with LeRobot's image
stat shape (3, 1, 1); ``count`` is the number of samples (frames), as LeRobot counts them.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["ImageStats", "RunningStats"]


class RunningStats:
    """Statistics of a stream of samples of shape ``shape`` (float64 accumulators)."""

    def __init__(self, shape: tuple[int, ...]) -> None:
        self.shape = shape
        self.n = 0
        self.mean = np.zeros(shape)
        self.m2 = np.zeros(shape)  # sum of squared deviations from the mean
        self.min = np.full(shape, np.inf)
        self.max = np.full(shape, -np.inf)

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

    def merge(self, other: RunningStats) -> None:
        if other.shape != self.shape:
            raise ValueError(f"cannot merge statistics of shape {other.shape} into {self.shape}")
        self._fold(other.n, other.mean, other.m2, other.min, other.max)

    @property
    def std(self) -> NDArray[np.float64]:
        return np.sqrt(self.m2 / self.n) if self.n else np.zeros(self.shape)

    def to_dict(self, count: int | None = None) -> dict[str, list[Any]]:
        """LeRobot's per-feature layout: ``min, max, mean, std`` (lists of ``shape``) and ``count`` ([n])."""
        if not self.n:
            raise ValueError("no samples")
        return {"min": self.min.tolist(), "max": self.max.tolist(), "mean": self.mean.tolist(),
                "std": self.std.tolist(), "count": [int(self.n if count is None else count)]}


class ImageStats:
    """Per-channel statistics of (N, H, W, C) uint8 frames, scaled to [0, 1]."""

    def __init__(self, channels: int = 3) -> None:
        self.pixels = RunningStats((channels,))
        self.frames = 0

    def update(self, frames: NDArray[np.uint8]) -> None:
        f = np.asarray(frames)
        if not f.size:
            return
        c = f.shape[-1]
        flat = f.reshape(-1, c)
        n = len(flat)
        s = flat.sum(axis=0, dtype=np.uint64).astype(np.float64)  # exact integer sums
        sq = (flat.astype(np.uint32) ** 2).sum(axis=0, dtype=np.uint64).astype(np.float64)
        mean = s / n
        m2 = np.maximum(sq - s * mean, 0.0)
        self.pixels._fold(n, mean / 255.0, m2 / 255.0**2, flat.min(axis=0) / 255.0, flat.max(axis=0) / 255.0)
        self.frames += int(np.prod(f.shape[:-3])) if f.ndim >= 4 else 1

    def merge(self, other: ImageStats) -> None:
        self.pixels.merge(other.pixels)
        self.frames += other.frames

    def to_dict(self) -> dict[str, list[Any]]:
        d = self.pixels.to_dict(count=self.frames)
        return {k: v if k == "count" else [[[x]] for x in v] for k, v in d.items()}  # (C,) -> (C, 1, 1)
