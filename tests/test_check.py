"""umi check: the preflight of a user's recordings, on virtual and real files."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from pipelines.cli import app
from umi_ops.check import check_file, check_path


def test_a_virtual_session_is_usable_and_says_what_it_holds(slam_session) -> None:
    raw = Path(slam_session.scene_dir) / "raw_videos"  # 320x240: at 160x120 the finger tags are too small
    res = CliRunner().invoke(app, ["check", str(raw), "--frames", "4"])
    assert res.exit_code == 0, res.output
    checks = check_path(raw, frames=4)
    assert checks and all(c.usable for c in checks)
    assert all(c.finger_pairs == [0] for c in checks)  # the virtual gripper's finger tags, in view
    assert any(c.table_tag for c in checks)  # the mapping video sees the table tag
    facts = checks[0].facts
    assert facts["model"] == "HERO9 Black" and facts["serial"] != "none" and facts["IMU"].startswith("gyro 200 Hz")
    assert facts["stabilization"] == "off" and facts["lens"] == "Wide (VFOV W)"  # recorded as UMI sets a HERO9
    assert facts["rolling shutter"] == "readout not recorded in this file"  # the default camera's global shutter
    assert "files usable" in res.output


def test_real_gopro_clips_say_why_they_cannot_be_used(shared_dir: Path) -> None:
    hero7 = check_file(shared_dir / "gopro" / "gpmf-parser" / "hero7_e27b702.mp4", frames=3)
    assert not hero7.usable and hero7.facts["stabilization"] == "on (HS EIS)"
    assert any("HyperSmooth/EIS on" in p and "turn HyperSmooth off" in p for p in hero7.problems)
    assert hero7.facts["serial"] == "C3281324500963" and hero7.facts["lens"] == "Wide (VFOV W)"
    karma = check_file(shared_dir / "gopro" / "gpmf-parser" / "karma.mp4", frames=3)
    assert karma.facts["stabilization"] == "not recorded in this file" and karma.facts["serial"] == "none"
    assert karma.facts["IMU"] == "gyro 397 Hz, accelerometer 198 Hz"
    assert any("no finger tag pair" in p for p in karma.problems)  # a drone's camera: no gripper in view
    res = CliRunner().invoke(app, ["check", str(shared_dir / "gopro" / "gpmf-parser"), "--frames", "2"])
    assert res.exit_code == 1 and "0/3 files usable" in res.output


def test_the_real_umi_frame_shows_the_finger_and_table_tags(shared_dir: Path) -> None:
    c = check_file(shared_dir / "real" / "umi" / "hero9_frame_2704x2028.png")
    assert c.usable and c.finger_pairs == [0] and c.table_tag


def test_a_file_without_imu_is_not_usable(tmp_path: Path) -> None:
    """A GoPro-like MP4 whose GPMF track was dropped (what an editor's re-export does)."""
    import numpy as np

    from umi_ops.gopro.writer import ImuSeries, write_gopro_mp4

    t = np.arange(0, 1_000_000_000, 5_000_000, dtype=np.int64)
    imu = ImuSeries(t_ns=t, xyz=np.zeros((len(t), 3)))
    frames = (np.full((120, 160, 3), 40 * k % 255, np.uint8) for k in range(30))
    path = write_gopro_mp4(tmp_path / "GH010001.MP4", frames, fps=30, width=160, height=120, accl=imu, gyro=imu,
                           serial="C3441000000001", start_time_ns=1_780_000_000_000_000_000, telemetry=False)
    c = check_file(path, frames=2)
    assert not c.usable and any("no GPMF telemetry" in p for p in c.problems), c.problems
    res = CliRunner().invoke(app, ["check", str(path)])
    assert res.exit_code == 1 and "GH010001.MP4" in res.output


def test_a_broken_file_is_named_with_the_reason(tmp_path: Path) -> None:
    bad = tmp_path / "GH010001.MP4"
    bad.write_bytes(b"\x00" * 4096)
    (c,) = check_path(tmp_path)
    assert not c.usable and c.path == bad and "cannot be read" in c.problems[0]
    res = CliRunner().invoke(app, ["check", str(tmp_path / "missing.MP4")])
    assert res.exit_code == 1 and "no such file" in res.output


@pytest.mark.parametrize("name", ["robot_wrist_960x720_a.png"])
def test_a_robot_wrist_frame(shared_dir: Path, name: str) -> None:
    c = check_file(shared_dir / "real" / "umi" / name)
    assert c.facts["resolution"].startswith("960x720") and c.table_tag
