"""Recordings split into chapter files (GH01xxxx, GH02xxxx, ...) are read as one video.

The same virtual session is rendered twice, once whole and once with every recording split into chapters
(the demo into three): ingest must give the same frames, frame times, IMU and roles, and one proxy
per chaptered recording that decodes to the recording's frames in order.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow.compute as pc
import pytest

from umi_ops.ingest.registry import scan_raw_videos
from umi_ops.ingest.videos import chapter_name, chapter_of, ingest_scene


@pytest.fixture(scope="module")
def sessions(tiny_session: Any, tmp_path_factory: pytest.TempPathFactory, make_tiny_config: Any) -> tuple[Any, Any]:
    """The tiny session, and the same session recorded with every recording split into chapters."""
    from umi_ops.sim.session import synthesize

    demo_s = next(v["duration_s"] for v in tiny_session.videos if v["role"] == "demo")
    split = synthesize(make_tiny_config(tmp_path_factory.mktemp("split"), scene="split", chapter_s=demo_s / 2.9))
    return tiny_session, split


def _ingest(scene_dir: Path, proxies: Path) -> Any:
    return ingest_scene(scene_dir, scan_raw_videos(scene_dir), proxy_dir=proxies)


def test_chapter_names_round_trip() -> None:
    assert chapter_of("GH030012.MP4") == ("GH", "0012", 3)
    assert chapter_of("gx010007.mp4") == ("GX", "0007", 1)
    assert chapter_of("GOPR0042.MP4") == ("GOPR", "0042", 1)
    assert chapter_of("GP010042.MP4") == ("GOPR", "0042", 2)
    assert chapter_of("demo.mp4") is None
    for name in ("GH030012.MP4", "GX010007.MP4", "GOPR0042.MP4", "GP020042.MP4"):
        c = chapter_of(name)
        assert c is not None and chapter_name(*c) == name


def test_a_recording_in_three_chapters_reads_as_one_video(sessions: tuple[Any, Any], tmp_path: Path) -> None:
    whole, split = sessions
    demo = next(v for v in split.videos if v["role"] == "demo")
    assert len(demo["chapters"]) == 3, demo.get("chapters")
    a = _ingest(whole.scene_dir, tmp_path / "pa")
    b = _ingest(split.scene_dir, tmp_path / "pb")
    va, vb = a.videos.to_pylist(), b.videos.to_pylist()
    ok_b = [r for r in vb if r["status"] == "ok"]
    assert [r["file_name"] for r in ok_b] == [r["file_name"] for r in va if r["status"] == "ok"]
    chapter_rows = [r for r in vb if r["status"] == "chapter"]
    assert len(chapter_rows) == len(vb) - len(ok_b) > 0
    assert all("read as part of it" in r["error"] for r in chapter_rows)
    by_name = {r["file_name"]: r for r in va}
    for r in ok_b:
        ref = by_name[r["file_name"]]
        for key in ("n_frames", "start_t_ns", "end_t_ns", "n_imu", "role", "gripper_id", "finger_cycles"):
            assert r[key] == ref[key], (r["file_name"], key, r[key], ref[key])
    rec = next(r for r in ok_b if r["role"] == "demo")
    assert rec["chapters"] == ",".join(demo["chapters"])
    # Continuous frame times and IMU, equal to the unsplit recording's.
    ref_id = by_name[rec["file_name"]]["video_id"]
    for table, other, key in ((a.frames, b.frames, "t_ns"), (a.imu, b.imu, "t_ns"), (a.imu, b.imu, "gx")):
        x = table.filter(pc.equal(table["video_id"], ref_id)).column(key).to_numpy()
        y = other.filter(pc.equal(other["video_id"], rec["video_id"])).column(key).to_numpy()
        assert len(x) > 100
        if table is a.imu and key == "t_ns":  # sample times are estimated per file from its payloads' STMP
            assert len(x) == len(y) and np.abs(x - y).max() < 100_000  # < 0.1 ms (samples 5 ms apart)
            assert np.all(np.diff(y) > 0)
        else:
            np.testing.assert_array_equal(x, y)
    # The proxy holds every frame of the three chapters, in order.
    proxy = Path(rec["work_path"])
    assert proxy.is_file() and proxy.parent == tmp_path / "pb"
    assert (rec["work_width"], rec["work_height"]) == (rec["width"], rec["height"])
    with av.open(str(proxy)) as c:
        got = [f.to_ndarray(format="gray").astype(np.float64) for f in c.decode(video=0)]
    with av.open(str(whole.scene_dir / "raw_videos" / rec["file_name"])) as c:
        ref_frames = [f.to_ndarray(format="gray").astype(np.float64) for f in c.decode(video=0)]
    assert len(got) == len(ref_frames) == rec["n_frames"]
    err = [float(np.abs(g - r).mean()) for g, r in zip(got, ref_frames, strict=True)]
    assert max(err) < 4.0, max(err)  # the same pictures, two lossy encodes apart
    n = len(got)

    def misfit(d: int) -> float:  # mean difference with the reference shifted by d frames
        return float(np.mean([np.abs(got[i] - ref_frames[i + d]).mean() for i in range(3, n - 3)]))

    fits = {d: misfit(d) for d in range(-2, 3)}
    assert min(fits, key=fits.__getitem__) == 0, fits  # no frame lost, doubled or moved at a chapter boundary


def test_a_missing_middle_chapter_is_an_error_naming_it(sessions: tuple[Any, Any], tmp_path: Path) -> None:
    _, split = sessions
    scene = tmp_path / "sessions" / "gap"
    shutil.copytree(split.scene_dir, scene)
    demo = next(v for v in split.videos if v["role"] == "demo")
    gone = demo["chapters"][1]
    (scene / "raw_videos" / gone).unlink()
    res = _ingest(scene, tmp_path / "proxies")
    rows = {r["file_name"]: r for r in res.videos.to_pylist()}
    for name in (demo["chapters"][0], demo["chapters"][2]):
        assert rows[name]["status"] == "error"
        assert f"chapter {gone} is missing" in rows[name]["error"]
        assert name in rows[name]["error"]
    others = [r for n, r in rows.items() if n not in demo["chapters"] and r["status"] != "chapter"]
    assert others and all(r["status"] == "ok" for r in others)
    assert set(res.frames.column("video_id").to_pylist()) == {r["video_id"] for r in others}
