"""Bad input in a copy of a tiny session: each file gets its row with the reason, the rest goes on."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import av
import pyarrow.compute as pc
import pytest

from umi_ops.ingest.registry import scan_raw_videos, sha256_file
from umi_ops.ingest.videos import IngestResult

DAY_NS = 86_400 * 1_000_000_000


def _rows(result: IngestResult) -> dict[str, dict[str, Any]]:
    return {r["file_name"]: r for r in result.videos.to_pylist()}


def _decoded_frames(path: Path) -> list[Any]:
    with av.open(str(path)) as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]


@pytest.fixture(scope="module")
def bad_scene(tiny_session: Any, copy_scene: Any, write_clip: Any, tmp_path_factory: pytest.TempPathFactory) -> Path:
    scene = copy_scene(tiny_session.scene_dir, tmp_path_factory.mktemp("bad") / "bad_scene")
    raw = scene / "raw_videos"
    data = (raw / "GH010003.MP4").read_bytes()
    (raw / "GH019001.MP4").write_bytes(data[: len(data) // 2])  # copy cut off mid-file
    (raw / "GH019002.MP4").write_bytes(b"")
    (raw / "x.MP4").write_text("these are my notes, not a video\n")
    shutil.copyfile(raw / "GH010002.MP4", raw / "GH019003.MP4")  # the same file under a second name
    shutil.copyfile(raw / "GH010003.MP4", raw / "COPY_OF_DEMO.MP4")  # a copy first by name: the camera's is kept
    start = min(v["start_time_ns"] for v in tiny_session.videos)
    frames = _decoded_frames(raw / "GH010001.MP4")
    write_clip(raw / "PXL_0001.MP4", serial="none", start_time_ns=start, telemetry=False, frames=frames,
               n_frames=len(frames))  # the mapping video as a phone (or a re-encode) would write it
    write_clip(raw / "GH019004.MP4", serial="C3441000000004", start_time_ns=start + 2 * DAY_NS)
    return scene


@pytest.fixture(scope="module")
def bad_result(bad_scene: Path, ingest: Any) -> IngestResult:
    return ingest(bad_scene)


def test_every_file_has_one_row(bad_scene: Path, bad_result: IngestResult) -> None:
    reg = scan_raw_videos(bad_scene)
    assert bad_result.videos.num_rows == reg.num_rows == 10
    assert bad_result.videos["file_name"].to_pylist() == sorted(reg["file_name"].to_pylist())


@pytest.mark.parametrize(
    ("name", "status", "words"),
    [
        ("GH019001.MP4", "error", ["GH019001.MP4", "truncated"]),
        ("GH019002.MP4", "error", ["GH019002.MP4", "empty file (0 bytes)"]),
        ("x.MP4", "error", ["x.MP4", "not an MP4"]),
        ("GH019003.MP4", "duplicate", ["GH019003.MP4", "same content as GH010002.MP4"]),
        ("COPY_OF_DEMO.MP4", "duplicate", ["COPY_OF_DEMO.MP4", "same content as GH010003.MP4"]),
        ("PXL_0001.MP4", "error", ["PXL_0001.MP4", "no GPMF telemetry"]),
        ("GH019004.MP4", "error", ["GH019004.MP4", "+2.00 days from the scene's median start"]),
    ],
)
def test_bad_file_row(bad_result: IngestResult, name: str, status: str, words: list[str]) -> None:
    r = _rows(bad_result)[name]
    assert r["status"] == status
    for w in words:
        assert w in r["error"], r["error"]
    assert r["role"] is None and r["gripper_id"] is None


def test_good_files_stay_ok(tiny_session: Any, bad_result: IngestResult, truth: Any) -> None:
    rows = _rows(bad_result)
    for name, g in truth(tiny_session.scene_dir).items():
        assert rows[name]["status"] == "ok" and rows[name]["error"] is None
        assert (rows[name]["role"], rows[name]["gripper_id"]) == (g["role"], g["gripper_id"])
    ok_ids = {r["video_id"] for r in rows.values() if r["status"] == "ok"}
    assert set(bad_result.frames["video_id"].to_pylist()) == ok_ids
    assert set(bad_result.imu["video_id"].to_pylist()) == ok_ids


def test_inputs_unchanged(tiny_session: Any, bad_scene: Path, bad_result: IngestResult) -> None:
    raw = bad_scene / "raw_videos"
    for r in bad_result.videos.to_pylist():
        assert sha256_file(raw / r["file_name"]) == r["sha256"]
    for name in ("GH010001.MP4", "GH010002.MP4", "GH010003.MP4"):
        assert sha256_file(raw / name) == sha256_file(tiny_session.scene_dir / "raw_videos" / name)


def test_two_cameras_with_one_serial(
    tiny_session: Any, copy_scene: Any, write_clip: Any, ingest: Any, tmp_path: Path, truth: Any
) -> None:
    scene = copy_scene(tiny_session.scene_dir, tmp_path / "clash")
    demo = next(v for v in tiny_session.videos if v["role"] == "demo")
    write_clip(scene / "raw_videos" / "GX010001.MP4", serial=demo["serial"],
               start_time_ns=demo["start_time_ns"] + 2_000_000_000, n_frames=90)
    rows = _rows(ingest(scene))
    for name in ("GX010001.MP4", demo["file_name"]):
        assert rows[name]["status"] == "error"
        assert "two cameras report the same serial" in rows[name]["error"]
        assert demo["serial"] in rows[name]["error"] and name in rows[name]["error"]
    assert "GX010001.MP4" in rows[demo["file_name"]]["error"]
    for name, g in truth(tiny_session.scene_dir).items():
        if name != demo["file_name"]:
            assert rows[name]["status"] == "ok" and rows[name]["role"] == g["role"]


def test_unpaired_demo_in_two_camera_scene_is_rejected(
    tiny_bimanual: Any, copy_scene: Any, ingest: Any, tmp_path: Path, truth: Any
) -> None:
    scene = copy_scene(tiny_bimanual.scene_dir, tmp_path / "half")
    gt = truth(tiny_bimanual.scene_dir)
    demos = sorted(n for n, g in gt.items() if g["role"] == "demo")
    (scene / "raw_videos" / demos[1]).unlink()  # camera 1's demo is missing
    res = ingest(scene)
    rows = _rows(res)
    r = rows[demos[0]]
    assert r["status"] == "rejected" and r["role"] == "demo" and r["pair_id"] is None
    assert demos[0] in r["error"] and "no overlapping video from the other camera" in r["error"]
    assert res.frames.filter(pc.equal(res.frames["video_id"], r["video_id"])).num_rows == r["n_frames"]
    assert all(rows[n]["status"] == "ok" for n in rows if n != demos[0])
