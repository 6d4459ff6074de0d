"""The DuckDB catalog over Parquet artifacts, and `umi sql` / `umi scenes` on it."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pytest
from typer.testing import CliRunner

from umi_ops.artifacts import write_artifact
from umi_ops.catalog import build_catalog, query
from umi_ops.cli import app


def test_catalog_views_union_scenes(tmp_path: Path) -> None:
    for scene, roles in (("a", ["mapping", "demo", "demo"]), ("b", ["mapping", "gripper_calibration"])):
        videos = pa.table({"scene": [scene] * len(roles), "role": roles, "status": ["ok"] * len(roles),
                           "duration_s": [1.0] * len(roles)})
        write_artifact(tmp_path, "video_timestamps", scene, {"videos": videos})
    info = build_catalog(tmp_path)
    assert info.views["videos"] == 5 and "frames" not in info.views
    cols, rows = query(tmp_path, "SELECT role, count(*) AS n FROM videos GROUP BY role ORDER BY role")
    assert cols == ["role", "n"]
    assert rows == [("demo", 2), ("gripper_calibration", 1), ("mapping", 2)]
    r = CliRunner().invoke(app, ["sql", "SELECT count(*) AS n FROM videos", "--data-root", str(tmp_path)])
    assert r.exit_code == 0 and "5" in r.output and "(1 row)" in r.output
    bad = CliRunner().invoke(app, ["sql", "SELECT * FROM nope", "--data-root", str(tmp_path)])
    assert bad.exit_code != 0 and "nope" in bad.output
    typo = CliRunner().invoke(app, ["sql", "SELECT * FROM video", "--data-root", str(tmp_path)])
    assert typo.exit_code == 2 and 'Did you mean "videos"' in typo.output and "LINE 1:" in typo.output
    empty = CliRunner().invoke(app, ["sql", "  ", "--data-root", str(tmp_path)])
    assert empty.exit_code == 2 and "empty SQL statement" in empty.output and "Traceback" not in empty.output
    assert len(empty.output.strip().splitlines()) == 1


def test_sql_without_catalog_says_so(tmp_path: Path) -> None:
    r = CliRunner().invoke(app, ["sql", "SELECT 1", "--data-root", str(tmp_path)])
    assert r.exit_code != 0 and "no catalog yet" in r.output


def test_catalog_job_progress_lines_and_a_quiet_console(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    """A real Dagster run watched through its event log: start and finish lines per step with the asset's own
    message, while Dagster's console logger stays quiet (QUIET) unless asked to be verbose."""
    from pipelines.definitions import defs
    from pipelines.run import QUIET, instance_for, make_new_run_id, watching

    root = tmp_path / "umi_data"
    write_artifact(root, "video_timestamps", "a", {"videos": pa.table({"scene": ["a"], "role": ["demo"]})})
    monkeypatch.setenv("UMI_DATA", str(root))
    monkeypatch.setenv("DAGSTER_HOME", str(tmp_path / "dagster_home"))
    instance = instance_for(root)
    lines: list[str] = []
    run_id = make_new_run_id()
    with watching(instance, run_id, "catalog", lines.append, every_s=0.05):
        res = defs.resolve_job_def("catalog_job").execute_in_process(instance=instance, run_id=run_id,
                                                                     run_config=QUIET)
    assert res.success
    assert lines[0] == "catalog | episode_catalog: started"
    assert any(ln.startswith("catalog | episode_catalog: catalog ") and "videos" in ln for ln in lines)
    assert lines[-1].startswith("catalog | episode_catalog: done in ")
    captured = capsys.readouterr()
    assert "STEP_START" not in captured.out + captured.err
