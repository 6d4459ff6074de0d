"""``umi gopro`` through typer's CliRunner."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest
import typer
from typer.testing import CliRunner

from umi_ops.gopro.cli import main
from umi_ops.gopro.reader import IMU_SCHEMA


@pytest.fixture(scope="module")
def app() -> typer.Typer:
    a = typer.Typer()
    a.command()(main)
    return a


def test_describes_a_file_and_writes_the_imu_table(app, written, tmp_path: Path) -> None:
    out = tmp_path / "imu" / "x.parquet"
    r = CliRunner().invoke(app, [str(written.path), "--imu-out", str(out), "--video-id", "cam0_demo"])
    assert r.exit_code == 0, r.output
    for text in (
        "HERO9 Black",
        "C3441325123456",
        "30000/1001",
        "64x48",
        "90 frames",
        "ACCL",
        "GYRO",
        "ZXY",
        "200.00 Hz",
    ):
        assert text in r.stdout
    t = pq.read_table(out)
    assert t.schema.equals(IMU_SCHEMA)
    assert t.num_rows == len(written.gyro)
    assert set(t.column("video_id").to_pylist()) == {"cam0_demo"}
    assert [p.name for p in out.parent.iterdir()] == ["x.parquet"]  # no temporary left behind


def test_default_video_id_is_the_stem(app, written, tmp_path: Path) -> None:
    out = tmp_path / "y.parquet"
    r = CliRunner().invoke(app, [str(written.path), "--imu-out", str(out)])
    assert r.exit_code == 0, r.output
    assert set(pq.read_table(out).column("video_id").to_pylist()) == {written.path.stem}


def test_payload_file_without_video_facts(app, real_file) -> None:
    p = real_file("dustin-gpmf/grass.gpmf")
    r = CliRunner().invoke(app, [str(p)])
    assert r.exit_code == 0, r.output
    assert "HERO8 Black" in r.stdout and "video:      none" in r.stdout and "zxY -> ZXY" in r.stdout


def test_bad_file_gives_one_line_and_exit_1(app, tmp_path: Path) -> None:
    p = tmp_path / "broken.MP4"
    p.write_text("definitely not a video file, just some words\n")
    out = tmp_path / "never.parquet"
    r = CliRunner().invoke(app, [str(p), "--imu-out", str(out)])
    assert r.exit_code == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and str(p) in lines[0] and "not an MP4" in lines[0]
    assert not out.exists()
