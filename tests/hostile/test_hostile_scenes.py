"""Hostile inputs through the whole per-scene chain (``umi run`` in a child process, as a user runs it).

Each scene is built from a virtual session and holds several hostile cases at once. Every case must
(a) leave a reason that names the file and the cause in the right table, (b) let every other video of
the scene go on to the end, and (c) leave every raw input byte-identical.
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path
from typing import Any

import pytest

from umi_ops.catalog import query

# ----------------------------------------------------------------------------- scene "hostile"
# From the 320x240 SLAM session (mapping GH010001, calibration GH010002, demo GH010003), plus:
BROKEN = {
    "GH019001.MP4": ("error", ["truncated"]),  # a copy cut off mid-file
    "GH019002.MP4": ("error", ["empty file (0 bytes)"]),
    "NOTES.MP4": ("error", ["not an MP4"]),  # a text file named .MP4
    "PXL_0001.MP4": ("error", ["no GPMF telemetry"]),  # a demo as a phone (or a re-encode) writes it
    "GH010003_1.MP4": ("duplicate", ["same content as GH010003.MP4"]),  # the demo copied twice
    "GH010007.MP4": ("error", ["+2.00 days from the scene's median start"]),  # camera clock off
    "GH010008.MP4": ("error", ["cannot read (Permission denied)"]),  # mode 000
}
CORRUPT, COVERED, LOST = "GH010004.MP4", "GH010005.MP4", "GH010006.MP4"


@pytest.fixture(scope="module")
def hostile_scene(slam_session: Any, hostile: Any, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    if not hostile.can_drop_root_read():
        pytest.skip("running as root without setpriv: a mode-000 file cannot be made unreadable")
    root = tmp_path_factory.mktemp("hostile") / "umi_data"
    raw = hostile.copy_raw(slam_session.scene_dir, root / "sessions" / "hostile")
    demo = raw / "GH010003.MP4"
    data = demo.read_bytes()
    (raw / "GH019001.MP4").write_bytes(data[: len(data) // 2])
    (raw / "GH019002.MP4").write_bytes(b"")
    (raw / "NOTES.MP4").write_text("these are my notes, not a video\n")
    shutil.copyfile(demo, raw / "GH010003_1.MP4")
    rec = hostile.read_recording(demo)
    n = len(rec.frames)
    step = (n * rec.fps.denominator * 1_000_000_000) // rec.fps.numerator + 30 * 1_000_000_000

    def later(k: int, **kw: Any) -> Any:  # the same camera, k recordings later
        return dataclasses.replace(rec, start_time_ns=rec.start_time_ns + k * step, **kw)

    hostile.write_recording(raw / "PXL_0001.MP4", later(1), telemetry=False)
    hostile.write_recording(raw / CORRUPT, later(2))
    payload = hostile.corrupt_telemetry_payload(raw / CORRUPT)
    hostile.write_recording(raw / COVERED, later(3, frames=hostile.covered(rec.frames)))
    lost = (n // 3, n // 3 + 120)  # a finger over the lens for 4 s in the middle
    hostile.write_recording(raw / LOST, later(4, frames=hostile.covered(rec.frames, *lost)))
    hostile.write_recording(raw / "GH010007.MP4",
                            dataclasses.replace(rec, start_time_ns=rec.start_time_ns + 2 * hostile.DAY_NS))
    shutil.copyfile(demo, raw / "GH010008.MP4")
    before = hostile.sha256s(raw)
    hostile.make_unreadable(raw / "GH010008.MP4")
    run = hostile.run_umi(root, "run", "hostile", drop_root_read=True)
    return {"root": root, "raw": raw, "run": run, "before": before, "payload": payload, "lost": lost}


def _videos(root: Path, scene: str) -> dict[str, dict[str, Any]]:
    cols, rows = query(root, f"SELECT * FROM videos WHERE scene = '{scene}'")
    return {r[cols.index("file_name")]: dict(zip(cols, r, strict=True)) for r in rows}


def _episodes(root: Path, video: str) -> list[dict[str, Any]]:
    cols, rows = query(root, f"SELECT * FROM episodes WHERE video_ids LIKE '%{video}%' ORDER BY start_t_ns, episode_id")
    return [dict(zip(cols, r, strict=True)) for r in rows]


def test_the_run_goes_on_and_checks_report(hostile_scene: dict[str, Any]) -> None:
    run = hostile_scene["run"]
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    out = run.stdout + run.stderr
    assert "hostile: ok" in out and "raw_videos_readable" in out and "frames_kept" in out


@pytest.mark.parametrize("name", sorted(BROKEN))
def test_each_broken_file_has_its_reason(hostile_scene: dict[str, Any], name: str) -> None:
    status, words = BROKEN[name]
    row = _videos(hostile_scene["root"], "hostile")[name]
    assert row["status"] == status and row["role"] is None
    assert name in row["error"], row["error"]
    for w in words:
        assert w in row["error"], row["error"]


def test_every_usable_video_is_processed_to_the_end(hostile_scene: dict[str, Any]) -> None:
    root = hostile_scene["root"]
    v = _videos(root, "hostile")
    assert [v[n]["role"] for n in ("GH010001.MP4", "GH010002.MP4", "GH010003.MP4")] == \
        ["mapping", "gripper_calibration", "demo"]
    _, m = query(root, "SELECT status FROM scene_maps WHERE scene = 'hostile'")
    _, cal = query(root, "SELECT status FROM gripper_calibrations WHERE scene = 'hostile'")
    assert m == [("ok",)] and cal == [("ok",)]
    _, loc = query(root, "SELECT kept_fraction FROM localization WHERE file_name = 'GH010003.MP4'")
    assert loc[0][0] > 0.99
    (ep,) = _episodes(root, "GH010003")
    assert ep["valid"] and ep["duration_s"] > 10.0


def test_corrupted_telemetry_payload_is_skipped_and_said(hostile_scene: dict[str, Any]) -> None:
    """A bad sector in the middle of the GPMF track: the payload (1 s of IMU) is dropped with a warning naming
    it; the video, its IMU around the hole and its episode go on."""
    root = hostile_scene["root"]
    row = _videos(root, "hostile")[CORRUPT]
    assert row["status"] == "ok" and row["role"] == "demo"
    assert f"payload {hostile_scene['payload']}" in row["warnings"] and "corrupted" in row["warnings"]
    _, loc = query(root, f"SELECT tracked, n_frames FROM localization WHERE file_name = '{CORRUPT}'")
    assert loc[0][0] == loc[0][1]  # every frame tracked: the IMU hole is not integrated across
    eps = _episodes(root, CORRUPT.removesuffix(".MP4"))
    assert [e["valid"] for e in eps] == [True] and eps[0]["duration_s"] > 9.0


def test_lens_covered_demo_is_rejected_with_why(hostile_scene: dict[str, Any]) -> None:
    root = hostile_scene["root"]
    _, loc = query(root, f"SELECT status, lost, n_frames, reason FROM localization WHERE file_name = '{COVERED}'")
    assert loc[0][0] == "failed" and loc[0][1] == loc[0][2] and loc[0][3]
    (ep,) = _episodes(root, COVERED.removesuffix(".MP4"))
    assert not ep["valid"] and ep["reject_kind"] == "no_usable_frames"
    assert "hostile/GH010005: no frame localized" in ep["reject_reason"], ep["reject_reason"]


def test_long_lost_stretch_splits_the_demo_with_the_reason(hostile_scene: dict[str, Any]) -> None:
    eps = _episodes(hostile_scene["root"], LOST.removesuffix(".MP4"))
    assert [e["valid"] for e in eps] == [True, False, True]
    gap = eps[1]
    assert gap["reject_kind"] == "dropped_stretch" and "tracking lost" in gap["reject_reason"]
    assert 3.5 < gap["duration_s"] < 4.5  # the 4 s the lens was covered


def test_raw_inputs_are_unchanged(hostile_scene: dict[str, Any], hostile: Any) -> None:
    raw = hostile_scene["raw"]
    (raw / "GH010008.MP4").chmod(0o644)
    assert hostile.sha256s(raw) == hostile_scene["before"]
    assert not any(p.name.startswith(".") for p in raw.iterdir())  # nothing written beside the inputs


def test_doctor_lists_every_problem(hostile_scene: dict[str, Any], hostile: Any) -> None:
    doc = hostile.run_umi(hostile_scene["root"], "doctor", "hostile")
    assert doc.returncode == 1, doc.stdout + doc.stderr
    for name in [*BROKEN, COVERED]:
        assert f"{name}" in doc.stdout, (name, doc.stdout)
    assert "what to do:" in doc.stdout


# ----------------------------------------------------------------------------- rendered odd sessions
@pytest.fixture(scope="module")
def odd_scene(make_tiny_config: Any, hostile: Any, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A person printed the wrong table tag (id 21) and held the gripper up for calibration without ever
    working the fingers; alone in a fresh data root (no earlier calibration to fall back on)."""
    from umi_ops.config import TagConfig
    from umi_ops.sim.session import synthesize

    root = tmp_path_factory.mktemp("odd") / "umi_data"
    synthesize(make_tiny_config(root, scene="odd", tags=TagConfig(table_tag_id=21), calibration_cycles=0))
    before = hostile.sha256s(root / "sessions" / "odd" / "raw_videos")
    return {"root": root, "before": before, "run": hostile.run_umi(root, "run", "odd")}


def test_mapping_without_the_table_tag_says_which_tag_it_saw(odd_scene: dict[str, Any]) -> None:
    root = odd_scene["root"]
    assert odd_scene["run"].returncode == 0, odd_scene["run"].stderr[-3000:]
    _, m = query(root, "SELECT status, reason FROM scene_maps")
    assert m[0][0] == "failed"
    for w in ("no usable mapping video", "GH010001.MP4", "table tag (id 13) in only 0 of", "tag 21 in"):
        assert w in m[0][1], m[0][1]
    eps = _episodes(root, "odd/")
    assert len(eps) == 3 and all(not e["valid"] and "no frame localized" in e["reject_reason"] for e in eps)


def test_calibration_whose_fingers_never_open_says_so(odd_scene: dict[str, Any], hostile: Any) -> None:
    root = odd_scene["root"]
    _, cal = query(root, "SELECT status, reason FROM gripper_calibrations")
    assert cal[0][0] == "error"
    for w in ("no gripper calibration video of gripper 0", "GH010002.MP4", "open and close 0 times"):
        assert w in cal[0][1], cal[0][1]
    _, w = query(root, "SELECT count(*) FROM gripper_widths WHERE gripper_width IS NOT NULL")
    assert w == [(0,)]  # no width is invented
    assert hostile.sha256s(root / "sessions" / "odd" / "raw_videos") == odd_scene["before"]
    doc = hostile.run_umi(root, "doctor", "odd")
    assert doc.returncode == 1
    for w in ("another id than the config's", "print and lay down the configured one", "open and close 0 times",
              "not localized: the scene has no map", "fix the map first"):
        assert w in doc.stdout, (w, doc.stdout)


def test_finger_tags_of_an_unknown_gripper_are_named(make_tiny_config: Any, hostile: Any, tmp_path: Path) -> None:
    """A gripper built with tags 24/25, which the tag config does not know: its videos say which tags they
    saw and its demo says it has no width for that reason."""
    from umi_ops.config import TagConfig
    from umi_ops.sim.session import synthesize

    root = tmp_path / "umi_data"
    synthesize(make_tiny_config(root, scene="stranger", workers=2, tags=TagConfig(finger_tag_ids=((24, 25),))))
    before = hostile.sha256s(root / "sessions" / "stranger" / "raw_videos")
    run = hostile.run_umi(root, "run", "stranger")
    assert run.returncode == 0, run.stderr[-3000:]
    v = _videos(root, "stranger")
    for row in v.values():
        assert row["gripper_id"] is None
        assert "gripper unknown: tags 24 in" in row["role_reason"] and "25 in" in row["role_reason"]
    assert v["GH010001.MP4"]["role"] == "mapping"  # the rest of the scene goes on
    (ep,) = _episodes(root, "GH010003")
    assert not ep["valid"] and "no gripper width known (gripper unknown: tags 24" in ep["reject_reason"]
    assert "(0,1 and 6,7)" in ep["reject_reason"]
    assert hostile.sha256s(root / "sessions" / "stranger" / "raw_videos") == before
    doc = hostile.run_umi(root, "doctor", "stranger")
    assert "[videos] GH010002.MP4: gripper unknown: tags 24" in doc.stdout
    assert "add this gripper's finger tags to the tag config" in doc.stdout


def test_scene_without_mapping_and_calibration_and_two_cameras_with_one_serial(
        tiny_session: Any, hostile: Any, tmp_path: Path) -> None:
    """Only a demo was copied, plus two clips from a second camera that report the same serial and overlap."""
    root = tmp_path / "umi_data"
    raw = hostile.copy_raw(tiny_session.scene_dir, root / "sessions" / "bare", names=["GH010003.MP4"])
    rec = hostile.read_recording(raw / "GH010003.MP4")
    clone = dataclasses.replace(rec, serial="C3441000000077", frames=rec.frames[:60])
    hostile.write_recording(raw / "GX010001.MP4", clone)
    hostile.write_recording(raw / "GX010002.MP4", dataclasses.replace(clone, start_time_ns=rec.start_time_ns
                                                                      + 500_000_000))
    before = hostile.sha256s(raw)
    run = hostile.run_umi(root, "run", "bare")
    assert run.returncode == 0, run.stderr[-3000:]
    v = _videos(root, "bare")
    for name in ("GX010001.MP4", "GX010002.MP4"):
        assert v[name]["status"] == "error" and "two cameras report the same serial" in v[name]["error"]
    assert v["GH010003.MP4"]["status"] == "ok" and v["GH010003.MP4"]["role"] == "demo"
    _, m = query(root, "SELECT reason FROM scene_maps")
    assert "no usable mapping video" in m[0][0] and "GH010003.MP4" in m[0][0]
    _, cal = query(root, "SELECT status, reason FROM gripper_calibrations")
    want = ("no gripper calibration video of gripper 0; or name a scene whose calibration of this gripper to use "
            "in manifest.yaml (gripper_calibration_from)")
    assert cal == [("error", want)]
    (ep,) = _episodes(root, "GH010003")
    assert not ep["valid"] and "no frame localized (the scene has no map" in ep["reject_reason"]
    assert hostile.sha256s(raw) == before
    doc = hostile.run_umi(root, "doctor", "bare")
    assert doc.returncode == 1 and "GX010001.MP4" in doc.stdout and "no gripper calibration video" in doc.stdout
