"""`umi run --executor multiprocess`: each step in a process of its own (Dagster's multiprocess executor, forked
from a server that has the stages imported), independent steps side by side; the scene lands with Parquet
byte-identical to the in-process run. And which executor `auto` picks for which footage."""

from __future__ import annotations

import os
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest

from tests.fixtures.sessions import artifact_digests
from tests.scale.conftest import reference_run, scene_root


def _clip(path: Path, width: int, height: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), mode="w") as c:
        s = c.add_stream("libx264", rate=Fraction(30000, 1001))
        s.width, s.height, s.pix_fmt = width, height, "yuv420p"
        for _ in range(2):
            for pkt in s.encode(av.VideoFrame.from_ndarray(np.zeros((height, width, 3), np.uint8), format="rgb24")):
                c.mux(pkt)
        for pkt in s.encode(None):
            c.mux(pkt)


def test_auto_runs_stages_in_processes_for_footage_above_the_working_resolution(tmp_path: Path) -> None:
    from pipelines.run import resolve_executor

    small, large = tmp_path / "small", tmp_path / "large"
    _clip(small / "raw_videos" / "GH010001.MP4", 640, 480)
    _clip(large / "raw_videos" / "GH010001.MP4", 640, 480)
    _clip(large / "raw_videos" / "GH010002.MP4", 1352, 1014)
    (large / "raw_videos" / "GH010003.MP4").write_bytes(b"not a video")  # ingest reports it; no verdict here
    assert resolve_executor("auto", small) == "in-process"
    assert resolve_executor("auto", large) == "multiprocess"
    assert resolve_executor("in-process", large) == "in-process"
    with pytest.raises(ValueError, match="unknown executor"):
        resolve_executor("threads", small)


@pytest.mark.e2e
def test_a_scene_with_each_stage_in_its_own_process_matches_the_in_process_run(
        tmp_path: Path, tiny_session, monkeypatch: pytest.MonkeyPatch) -> None:
    from dagster import DagsterEventType

    from pipelines.run import instance_for, materialize_scene

    root = scene_root(tmp_path, tiny_session, ("first",))
    reference = reference_run(root, ("first",))
    monkeypatch.setenv("DAGSTER_HOME", str(tmp_path / "dagster_home"))
    instance = instance_for(root)
    lines: list[str] = []
    run = materialize_scene("first", instance, say=lines.append, root=root, executor="multiprocess")
    assert run.success, run.failed_steps
    assert artifact_digests(root, "first") == reference["first"]
    pids = {r.event_log_entry.dagster_event.pid for r in instance.get_records_for_run(
        run.run_id, of_type=DagsterEventType.STEP_SUCCESS).records}
    assert os.getpid() not in pids and len(pids) >= 2, pids
    # the tag search needs only ingest, like the map: the two ran side by side
    stats = {s.step_key: s for s in instance.get_run_step_stats(run.run_id)}
    a, b = stats["scene_map"], stats["tag_detections"]
    assert a.start_time < b.end_time and b.start_time < a.end_time, (a, b)
    # progress reached the caller while the steps ran in other processes
    assert any(line.startswith("first | localized_trajectories: done") for line in lines), lines
