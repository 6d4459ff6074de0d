"""`umi synth` and `umi gopro` as a user runs them: clear one-line errors, nothing half-written."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from umi_ops.cli import app

runner = CliRunner()


def _synth(root: Path, *args: str):
    return runner.invoke(app, ["synth", "--data-root", str(root), *args])


def test_unknown_task_is_one_clear_line(tmp_path) -> None:
    r = _synth(tmp_path, "--task", "juggling")
    assert r.exit_code != 0
    assert "unknown task 'juggling'" in r.output and "cup_arrangement" in r.output
    assert not (tmp_path / "sessions").exists()


def test_existing_scene_needs_overwrite(tmp_path) -> None:
    (tmp_path / "sessions" / "s1").mkdir(parents=True)
    r = _synth(tmp_path, "--scene", "s1")
    assert r.exit_code != 0 and "already exists" in r.output and "--overwrite" in r.output


def test_unwritable_data_root(tmp_path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    r = _synth(blocker / "root")
    assert r.exit_code != 0 and "cannot write under" in r.output and str(blocker) in r.output


def test_wrong_gripper_count_for_task(tmp_path) -> None:
    r = _synth(tmp_path, "--task", "box_lift", "--grippers", "1")
    assert r.exit_code != 0 and "box_lift" in r.output and "2 gripper" in r.output


@pytest.mark.parametrize("workers", [1, 2])
def test_interrupted_synth_leaves_no_half_written_mp4(tmp_path, make_tiny_config, workers: int) -> None:
    tiny_config = make_tiny_config
    from umi_ops.sim.session import synthesize

    calls = {"n": 0}

    def stop(done: int, total: int) -> None:
        calls["n"] += 1
        if done >= 40:  # in the middle of the second video
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        synthesize(tiny_config(tmp_path, scene="cut", mapping_s=1.0, workers=workers), on_progress=stop)
    assert calls["n"] >= 40
    assert not (tmp_path / "sessions" / "cut").exists()
    assert list(tmp_path.rglob("*.MP4")) == [] and list(tmp_path.rglob("*.partial")) == []


def test_umi_gopro_prints_and_exports(tiny_session, tmp_path) -> None:
    mp4 = tiny_session.scene_dir / "raw_videos" / "GH010003.MP4"
    out = tmp_path / "imu.parquet"
    r = runner.invoke(app, ["gopro", str(mp4), "--imu-out", str(out)])
    assert r.exit_code == 0, r.output
    assert "HERO9 Black" in r.output and "ACCL" in r.output
    t = pq.read_table(out)
    assert t.column_names[:8] == ["video_id", "t_ns", "ax", "ay", "az", "gx", "gy", "gz"]
    assert t.num_rows > 1000


def test_synth_cli_end_to_end_with_contact_sheet(tmp_path) -> None:
    r = _synth(tmp_path, "--scene", "cli", "--demos", "0", "--width", "128", "--height", "96", "--workers", "1")
    assert r.exit_code == 0, r.output
    sheet = tmp_path / "sessions" / "cli" / "contact_sheet.png"
    assert sheet.is_file() and sheet.stat().st_size > 1000
    assert "raw_videos/GH010001.MP4" in r.output and "mapping" in r.output
