"""Real GoPro files from ../shared/gopro/gpmf-parser (HERO5 via Karma, HERO7, MAX) through ingest."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.compute as pc
import pytest

from umi_ops.ingest.videos import IngestResult

REAL = {
    # file: (model, serial, n_frames, width, height)
    "karma.mp4": ("HERO5 Black", None, 362, 854, 480),
    "hero7_e27b702.mp4": ("HERO7 Black", "C3281324500963", 352, 848, 480),
    "max-heromode.mp4": ("GoPro Max", "C3353424500199", 315, 848, 480),
}


def _scene(src: Path, names: list[str], dst: Path) -> Path:
    (dst / "raw_videos").mkdir(parents=True)
    for n in names:
        shutil.copyfile(src / n, dst / "raw_videos" / n)
    return dst


@pytest.mark.parametrize("name", sorted(REAL))
def test_real_file_ok(shared_gopro: Path, ingest: Any, tmp_path: Path, name: str) -> None:
    """One file per scene (the three were recorded years apart, see the next test)."""
    model, serial, n_frames, width, height = REAL[name]
    res: IngestResult = ingest(_scene(shared_gopro, [name], tmp_path / "real"))
    (r,) = res.videos.to_pylist()
    assert r["status"] == "ok", r["error"]
    assert (r["camera_model"], r["camera_serial"]) == (model, serial)
    assert (r["n_frames"], r["width"], r["height"]) == (n_frames, width, height)
    assert (r["fps_num"], r["fps_den"]) == (30000, 1001) and abs(r["fps"] - 29.97) < 0.01
    assert r["role"] in ("mapping", "demo") and r["gripper_id"] is None  # no UMI gripper in view
    assert r["pair_id"] is None
    f = res.frames
    assert f.num_rows == n_frames and f["t_ns"][0].as_py() == r["start_t_ns"]
    assert np.all(np.diff(f["t_ns"].to_numpy()) > 0)
    imu = res.imu.filter(pc.equal(res.imu["video_id"], r["video_id"]))
    assert imu.num_rows == r["n_imu"] > 1500 and 150 < r["imu_rate_hz"] < 450
    acc = np.stack([imu[c].to_numpy() for c in ("ax", "ay", "az")], axis=1)
    assert 7.0 < np.linalg.norm(acc.mean(axis=0)) < 12.5  # gravity, m/s²
    assert r["start_t_ns"] - 50_000_000 <= imu["t_ns"][0].as_py() <= r["end_t_ns"]


def test_real_files_from_different_years_in_one_scene(shared_gopro: Path, ingest: Any, tmp_path: Path) -> None:
    """Three cameras from 2017 and 2019 in one scene: no clock majority, so none is singled out."""
    res: IngestResult = ingest(_scene(shared_gopro, sorted(REAL), tmp_path / "mixed"))
    rows = {r["file_name"]: r for r in res.videos.to_pylist()}
    # Not an error: three unrelated cameras. Their demos pair with nothing, which a scene of
    # several cameras reports as rejected (kept, with frames and IMU), never as a clock fault.
    assert {r["status"] for r in rows.values()} <= {"ok", "rejected"}
    assert not any("days from the scene" in (r["error"] or "") for r in rows.values())
    assert all("clocks not compared" in (r["warnings"] or "") for r in rows.values())
    assert rows["karma.mp4"]["camera_serial"] is None and rows["karma.mp4"]["camera_model"]
    assert res.frames.num_rows == sum(r["n_frames"] for r in rows.values())
