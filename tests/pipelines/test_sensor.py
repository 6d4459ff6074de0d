"""The scene sensor: complete folders become partitions and runs; half-copied ones wait."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from dagster import DagsterInstance, build_sensor_context

from pipelines.resources import UmiData
from pipelines.sensors import scene_folder_sensor
from umi_ops.scenes import MARKER


def _scene(root: Path, name: str, files: dict[str, bytes], marker: bool) -> Path:
    raw = root / "sessions" / name / "raw_videos"
    raw.mkdir(parents=True)
    for n, b in files.items():
        (raw / n).write_bytes(b)
    if marker:
        (root / "sessions" / name / MARKER).write_text("")
    return raw


def _tick(instance: DagsterInstance, root: Path, cursor: str | None):
    ctx = build_sensor_context(instance=instance, cursor=cursor, resources={"umi": UmiData(root=str(root))})
    result = scene_folder_sensor(ctx)
    for req in result.dynamic_partitions_requests:
        instance.add_dynamic_partitions(req.partitions_def_name, list(req.partition_keys))
    return result


def test_complete_scene_becomes_partition_and_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("UMI_SENSOR_SETTLE_S", "3600")
    raw = _scene(tmp_path, "kitchen", {"GH010001.MP4": b"x" * 10}, marker=True)
    _scene(tmp_path, "copying", {"GH010001.MP4": b"y", ".GH010002.MP4.partial": b"z"}, marker=True)
    _scene(tmp_path, "no_marker", {"GH010001.MP4": b"w"}, marker=False)
    with DagsterInstance.ephemeral() as instance:
        r1 = _tick(instance, tmp_path, None)
        assert [q.partition_key for q in r1.run_requests] == ["kitchen"]
        # a queued run: tagged with its scene (one run per scene at a time), its stages sized to share the cores
        assert r1.run_requests[0].tags["umi/scene"] == "kitchen"
        assert r1.run_requests[0].run_config["resources"]["umi"]["config"]["workers"] >= 1
        assert instance.get_dynamic_partitions("scenes") == ["kitchen"]
        # Same files: no second run.
        r2 = _tick(instance, tmp_path, r1.cursor)
        assert r2.run_requests == []
        # A new file lands in the scene: a new run for that scene only.
        (raw / "GH010002.MP4").write_bytes(b"more")
        r3 = _tick(instance, tmp_path, r2.cursor)
        assert [q.partition_key for q in r3.run_requests] == ["kitchen"]
        assert r3.run_requests[0].run_key != r1.run_requests[0].run_key
        assert "copying" not in instance.get_dynamic_partitions("scenes")


def test_scene_without_marker_runs_once_it_settles(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("UMI_SENSOR_SETTLE_S", "0")
    raw = _scene(tmp_path, "garage", {"GH010001.MP4": b"a"}, marker=False)
    with DagsterInstance.ephemeral() as instance:
        r1 = _tick(instance, tmp_path, None)  # first look: not known to be stable yet
        assert r1.run_requests == []
        (raw / "GH010002.MP4").write_bytes(b"b")  # still copying
        r2 = _tick(instance, tmp_path, r1.cursor)
        assert r2.run_requests == []
        r3 = _tick(instance, tmp_path, r2.cursor)  # unchanged since the last look
        assert [q.partition_key for q in r3.run_requests] == ["garage"]
        assert json.loads(r3.cursor)["garage"]["requested"] is not None
