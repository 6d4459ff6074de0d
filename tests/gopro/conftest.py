"""Fixtures for the GoPro tests: the shared real samples and small synthetic recordings.

Helpers reach the tests as fixtures (``synth``, ``real_file``, ``shared_root``) so that the
test modules need no imports from this file.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from umi_ops.gopro.writer import ImuSeries, write_gopro_mp4

# tests/gopro/conftest.py -> parents[2] is the repository root; shared/ lies beside it.
SHARED = Path(__file__).resolve().parents[2].parent / "shared"


@dataclass
class Written:
    """A synthetic recording and the IMU series it was written from."""

    path: Path
    accl: ImuSeries
    gyro: ImuSeries


@dataclass(frozen=True)
class Synth:
    """Parameters and helpers of the synthetic recordings (64x48, 29.97 fps, 3.003 s)."""

    fps: Fraction = Fraction(30000, 1001)
    width: int = 64
    height: int = 48
    n_frames: int = 90
    #: 2024-01-10 18:56:53 plus exactly 12 frames of 1001/30000 s: on a timecode frame boundary.
    start_ns: int = 1_704_913_013 * 1_000_000_000 + 12 * 1001 * 1_000_000_000 // 30000
    serial: str = "C3441325123456"

    @property
    def frame_ns(self) -> float:
        return 1e9 / float(self.fps)

    @property
    def end_ns(self) -> int:
        return self.n_frames * 1001 * 1_000_000_000 // 30000

    @staticmethod
    def accl_signal(t_ns: np.ndarray) -> np.ndarray:
        t = t_ns / 1e9
        return np.stack(
            [0.8 * np.sin(2.0 * t), -9.81 + 0.3 * np.cos(3.0 * t), 1.5 * np.sin(0.7 * t) + 0.2], axis=1
        )

    @staticmethod
    def gyro_signal(t_ns: np.ndarray) -> np.ndarray:
        t = t_ns / 1e9
        return np.stack([0.5 * np.sin(4.0 * t), -0.3 * np.cos(1.3 * t), 0.1 * t - 0.2], axis=1)

    def frames(self, n: int | None = None) -> Iterator[np.ndarray]:
        for i in range(self.n_frames if n is None else n):
            a = np.zeros((self.height, self.width, 3), np.uint8)
            a[:, : (i % self.width) + 1] = (40 + i) % 256
            yield a

    def write(
        self,
        path: Path,
        *,
        accl_rate: float = 200.0,
        gyro_rate: float = 200.0,
        t0_ns: int = 0,
        jitter_ns: float = 0.0,
        frame_iter: Any = None,
        **kw: Any,
    ) -> Written:
        """Write a recording with IMU samples from ``t0_ns`` to the end of the video."""
        rng = np.random.default_rng(7)

        def times(rate: float) -> np.ndarray:
            t = t0_ns + np.arange(0, self.end_ns - t0_ns, 1e9 / rate)
            return np.round(t + rng.uniform(-jitter_ns, jitter_ns, t.shape)).astype(np.int64)

        ta, tg = times(accl_rate), times(gyro_rate)
        accl = ImuSeries(ta, self.accl_signal(ta))
        gyro = ImuSeries(tg, self.gyro_signal(tg))
        args: dict[str, Any] = {
            "fps": self.fps,
            "width": self.width,
            "height": self.height,
            "accl": accl,
            "gyro": gyro,
            "serial": self.serial,
            "start_time_ns": self.start_ns,
        }
        args.update(kw)
        out = write_gopro_mp4(path, frame_iter if frame_iter is not None else self.frames(), **args)
        return Written(out, accl, gyro)


@pytest.fixture(scope="session")
def synth() -> Synth:
    return Synth()


@pytest.fixture(scope="session")
def shared_root() -> Path:
    """``<repo>/../shared`` (may be absent; tests that need a file skip through ``real_file``)."""
    return SHARED


@pytest.fixture(scope="session")
def real_file() -> Callable[[str], Path]:
    """``real_file("gpmf-parser/karma.mp4")``: a file of ../shared/gopro, or skip the test."""

    def get(rel: str) -> Path:
        p = SHARED / "gopro" / rel
        if not p.is_file():
            pytest.skip(f"{p} is absent")
        return p

    return get


@pytest.fixture(scope="session")
def written(tmp_path_factory: pytest.TempPathFactory, synth: Synth) -> Written:
    """A 3-s, 64x48, 29.97 fps HERO9-style recording with 200 Hz synthetic IMU (written once)."""
    return synth.write(tmp_path_factory.mktemp("gopro") / "GX010001.MP4")
