"""Fixtures for the ingest tests: ingested tiny sessions, scene copies, small synthetic clips.

Helpers reach the tests as fixtures so that test modules import nothing from this file.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from umi_ops.gopro.writer import ImuSeries, write_gopro_mp4
from umi_ops.ingest.registry import scan_raw_videos
from umi_ops.ingest.videos import IngestResult, ingest_scene

# tests/ingest/conftest.py -> parents[2] is the repository root; shared/ lies beside it.
SHARED = Path(__file__).resolve().parents[2].parent / "shared"
FPS = Fraction(30000, 1001)


def _ingest(scene_dir: Path, **kw: Any) -> IngestResult:
    return ingest_scene(scene_dir, scan_raw_videos(scene_dir), **kw)


def _truth(scene_dir: Path) -> dict[str, dict[str, Any]]:
    data = json.loads((scene_dir / "ground_truth" / "session.json").read_text())
    return {v["file_name"]: v for v in data["videos"]}


@pytest.fixture(scope="session")
def ingest() -> Callable[..., IngestResult]:
    """``ingest(scene_dir, **kw)``: scan the scene's raw videos and ingest them."""
    return _ingest


@pytest.fixture(scope="session")
def truth() -> Callable[[Path], dict[str, dict[str, Any]]]:
    """``truth(scene_dir)``: ground_truth/session.json's videos by file name."""
    return _truth


@pytest.fixture(scope="session")
def tiny_ingest(tiny_session: Any) -> IngestResult:
    return _ingest(tiny_session.scene_dir)


@pytest.fixture(scope="session")
def bi_ingest(tiny_bimanual: Any) -> IngestResult:
    return _ingest(tiny_bimanual.scene_dir)


@pytest.fixture(scope="session")
def copy_scene() -> Callable[[Path, Path], Path]:
    """``copy_scene(src_scene_dir, dst_scene_dir)``: a new scene with copies of the source MP4s."""

    def copy(src: Path, dst: Path) -> Path:
        (dst / "raw_videos").mkdir(parents=True)
        for p in sorted((src / "raw_videos").glob("*.MP4")):
            shutil.copyfile(p, dst / "raw_videos" / p.name)
        return dst

    return copy


@pytest.fixture(scope="session")
def write_clip() -> Callable[..., Path]:
    """``write_clip(path, serial=..., start_time_ns=..., n_frames=60, telemetry=True, frames=None)``:
    a small 160x120 29.97 fps GoPro-style (with ``telemetry=False`` phone-style) recording of
    ``frames`` (RGB arrays; moving stripes by default) and a still camera's IMU (gravity on y,
    200 Hz). With ``frames`` given, ``n_frames`` must be their number."""

    def write(
        path: Path, *, serial: str, start_time_ns: int, n_frames: int = 60, telemetry: bool = True,
        frames: Any = None,
    ) -> Path:
        end_ns = n_frames * 1001 * 1_000_000_000 // 30000
        t = np.arange(0, end_ns, 5_000_000, dtype=np.int64)
        rng = np.random.default_rng(0)
        accl = ImuSeries(t, np.array([0.0, 9.81, 0.0]) + rng.normal(0, 0.02, (len(t), 3)))
        gyro = ImuSeries(t, rng.normal(0, 0.005, (len(t), 3)))

        def stripes() -> Any:
            for i in range(n_frames):
                a = np.full((120, 160, 3), 90, np.uint8)
                a[:, : (i * 3) % 160 + 1] = 160
                yield a

        return write_gopro_mp4(
            path, stripes() if frames is None else frames, fps=FPS, width=160, height=120, accl=accl, gyro=gyro, serial=serial,
            start_time_ns=start_time_ns, telemetry=telemetry,
        )

    return write


@pytest.fixture(scope="session")
def shared_gopro() -> Path:
    d = SHARED / "gopro" / "gpmf-parser"
    if not d.is_dir():
        pytest.skip(f"{d} is absent")
    return d
