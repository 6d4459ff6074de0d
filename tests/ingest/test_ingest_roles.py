"""The role rules on hand-made features (fast), the tag sampler on drawn tags, the manifest."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from umi_ops.config import TagConfig
from umi_ops.ingest.roles import (
    ContentFeatures,
    ManifestError,
    TagSampler,
    VideoFacts,
    assign_roles,
    finger_cycles,
    load_manifest,
)
from umi_ops.ingest.videos import IngestResult
from umi_ops.scenes import dataset_task, scene_task

S = 1_000_000_000


def _features(
    *, pair: int | None = 0, n: int = 40, distance: Any = None, table: int = 20, gyro: float | None = 0.4
) -> ContentFeatures:
    frames = tuple(n if k == pair else 0 for k in range(2))
    d = np.asarray(distance if distance is not None else np.full(n if pair is not None else 0, 50.0), np.float64)
    return ContentFeatures(n_sampled=n, sample_step=10, table_frames=table, pair_frames=frames, distance_px=d,
                           gyro_mean_rad_s=gyro, duration_s=n / 3)


def _video(name: str, serial: str, start_s: float, end_s: float, f: ContentFeatures) -> VideoFacts:
    return VideoFacts(name, serial, int(start_s * S), int(end_s * S), f)


CYCLES = 30 + 25 * np.cos(np.linspace(0, 2 * np.pi * 5, 50))  # five open/close cycles, px
GRASP = np.r_[np.full(10, 55.0), np.full(20, 47.0), np.full(10, 55.0)]  # one grasp and release


def test_finger_cycles() -> None:
    assert finger_cycles(CYCLES) == 5
    assert finger_cycles(GRASP) == 0  # closes to 85% of open: no calibration stroke
    assert finger_cycles(np.r_[np.full(10, 55.0), np.full(10, 20.0), np.full(10, 55.0)]) == 1
    assert finger_cycles(np.full(30, 50.0)) == 0
    assert finger_cycles(np.zeros(0)) == 0


def test_rules_on_one_camera() -> None:
    vids = [
        _video("A.MP4", "C1", 0, 30, _features(table=20, gyro=0.3)),
        _video("B.MP4", "C1", 40, 55, _features(distance=CYCLES, n=50, table=0, gyro=0.05)),
        _video("C.MP4", "C1", 60, 80, _features(distance=GRASP, table=30, gyro=0.5)),
        _video("D.MP4", "C1", 90, 110, _features(pair=None, table=0, gyro=0.6)),
    ]
    out = assign_roles("s", vids)
    assert [d.role for d in out] == ["mapping", "gripper_calibration", "demo", "demo"]
    assert [d.gripper_id for d in out] == [0, 0, 0, 0]
    assert "inherited from camera C1" in out[3].role_reason
    assert all(d.status == "ok" and d.pair_id is None for d in out)
    assert out[1].finger_tag_ids == "0,1"


def test_calibration_needs_a_still_camera() -> None:
    vids = [
        _video("A.MP4", "C1", 0, 30, _features(gyro=0.3)),
        _video("B.MP4", "C1", 40, 55, _features(distance=CYCLES, n=50, gyro=1.5)),
    ]
    out = assign_roles("s", vids)
    assert out[1].role == "demo" and "camera moves" in out[1].role_reason


def test_mapping_needs_no_actuation_and_the_table_tag() -> None:
    vids = [
        _video("A.MP4", "C1", 0, 30, _features(distance=GRASP)),  # grasps: a demo
        _video("B.MP4", "C1", 40, 60, _features(table=0)),  # no table tag
        _video("C.MP4", "C1", 70, 90, _features(table=10)),
    ]
    out = assign_roles("s", vids)
    assert [d.role for d in out] == ["demo", "demo", "mapping"]
    assert "gripper actuates" in out[0].role_reason and "table tag (id 13) in only 0" in out[1].role_reason


def test_bimanual_pairing_rejection_and_sides() -> None:
    vids = [
        _video("A1.MP4", "C1", 0, 30, _features(pair=0)),  # mapping of camera 1
        _video("B1.MP4", "C2", 35, 60, _features(pair=1)),  # mapping of camera 2
        _video("A2.MP4", "C1", 100, 120, _features(pair=0, distance=GRASP)),
        _video("B2.MP4", "C2", 100.2, 119.9, _features(pair=1, distance=GRASP)),
        _video("A3.MP4", "C1", 130, 140, _features(pair=0, distance=GRASP)),  # its partner is missing
        _video("A4.MP4", "C1", 150, 160, _features(pair=0, distance=GRASP)),
        _video("B4.MP4", "C2", 160.05, 170, _features(pair=1, distance=GRASP)),  # touches A4 within 0.1 s
    ]
    out = {v.file_name: d for v, d in zip(vids, assign_roles("sc", vids), strict=True)}
    assert out["A1.MP4"].role == "mapping" and out["B1.MP4"].role == "mapping"
    assert out["A2.MP4"].pair_id == out["B2.MP4"].pair_id == "sc/pair000"
    assert (out["A2.MP4"].gripper_side, out["B2.MP4"].gripper_side) == ("left", "right")
    assert out["A4.MP4"].pair_id == out["B4.MP4"].pair_id == "sc/pair001"
    a3 = out["A3.MP4"]
    assert a3.status == "rejected" and a3.pair_id is None
    assert a3.error is not None and "A3.MP4: no overlapping video from the other camera" in a3.error
    assert all(d.status == "ok" for n, d in out.items() if n != "A3.MP4")


def test_serial_seen_with_two_grippers_is_reported() -> None:
    vids = [
        _video("A.MP4", "C1", 0, 30, _features(pair=0)),
        _video("B.MP4", "C1", 40, 60, _features(pair=1, distance=GRASP)),
    ]
    out = assign_roles("s", vids)
    assert [d.gripper_id for d in out] == [0, 1]
    assert all("camera C1 seen with gripper ids 0 and 1" in d.role_reason for d in out)


def test_manifest_overrides_guesses() -> None:
    vids = [
        _video("A.MP4", "C1", 0, 30, _features()),
        _video("B.MP4", "C1", 40, 60, _features(pair=None, distance=GRASP)),
    ]
    manifest = {"videos": {"A.MP4": {"role": "demo"}, "B.MP4": {"role": "mapping", "gripper_id": 1}}}
    out = assign_roles("s", vids, manifest=manifest)
    assert [d.role for d in out] == ["demo", "mapping"]
    assert out[1].gripper_id == 1 and out[1].finger_tag_ids == "6,7"
    assert "mapping: manifest" in out[1].role_reason and "gripper 1: manifest" in out[1].role_reason
    assert "demo: manifest" in out[0].role_reason


def test_load_manifest(tmp_path: Path) -> None:
    assert load_manifest(tmp_path) is None
    (tmp_path / "manifest.yaml").write_text("videos:\n  GH010001.MP4: {role: mapping, gripper_id: 0}\n")
    assert load_manifest(tmp_path) == {"videos": {"GH010001.MP4": {"role": "mapping", "gripper_id": 0}}}
    for bad in ("videos:\n  A.MP4: {role: mapp}\n", "videos:\n  A.MP4: {gripper_id: -1}\n",
                "vids: {}\n", "videos: [1, 2]\n", "videos: {A.MP4: {side: left}}\n", "videos: {a: [\n",
                "task: ''\n", "task: [1]\n"):
        (tmp_path / "manifest.yaml").write_text(bad)
        with pytest.raises(ManifestError, match="manifest.yaml"):
            load_manifest(tmp_path)


def test_scene_task_from_the_manifest_else_the_virtual_task(tmp_path: Path) -> None:
    a, b, c = tmp_path / "sessions" / "a", tmp_path / "sessions" / "b", tmp_path / "sessions" / "c"
    for d in (a, b, c):
        (d / "ground_truth").mkdir(parents=True)
    (a / "manifest.yaml").write_text("task: wipe the table\nvideos: {}\n")
    (b / "ground_truth" / "session.json").write_text('{"task": "cup_arrangement"}')
    assert scene_task(a) == "wipe the table"
    assert scene_task(b) == "put the cup on the saucer with its handle to the left"
    assert scene_task(c) is None
    assert dataset_task(tmp_path, ["c", "b", "a", "b"]) == (
        "wipe the table; put the cup on the saucer with its handle to the left; c")


def test_manifest_file_in_scene(tiny_session: Any, copy_scene: Any, ingest: Any, tmp_path: Path) -> None:
    scene = copy_scene(tiny_session.scene_dir, tmp_path / "with_manifest")
    (scene / "manifest.yaml").write_text(
        "videos:\n  GH010003.MP4: {role: mapping, gripper_id: 1}\n  GH010001.MP4: {role: demo}\n"
    )
    rows = {r["file_name"]: r for r in ingest(scene).videos.to_pylist()}
    assert rows["GH010003.MP4"]["role"] == "mapping" and rows["GH010003.MP4"]["gripper_id"] == 1
    assert rows["GH010003.MP4"]["finger_tag_ids"] == "6,7"
    assert "manifest" in rows["GH010003.MP4"]["role_reason"]
    assert rows["GH010001.MP4"]["role"] == "demo" and "manifest" in rows["GH010001.MP4"]["role_reason"]
    assert rows["GH010002.MP4"]["role"] == "gripper_calibration"  # still guessed
    assert "manifest" not in rows["GH010002.MP4"]["role_reason"]


def test_manifest_argument_can_unset_a_gripper(tiny_session: Any, tiny_ingest: IngestResult, ingest: Any) -> None:
    res = ingest(tiny_session.scene_dir, manifest={"videos": {"GH010002.MP4": {"gripper_id": None}}})
    rows = {r["file_name"]: r for r in res.videos.to_pylist()}
    assert rows["GH010002.MP4"]["gripper_id"] is None and rows["GH010002.MP4"]["finger_tag_ids"] is None
    assert rows["GH010001.MP4"] == {r["file_name"]: r for r in tiny_ingest.videos.to_pylist()}["GH010001.MP4"]


@pytest.mark.parametrize("side_px", [10, 60])
def test_tag_sampler_finds_small_and_large_tags(side_px: int) -> None:
    """Tags drawn on a grey frame: decoded by OpenCV when large, by the low-res matcher when tiny."""
    tags = TagConfig()
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    h, w = (120, 160) if side_px < 20 else (480, 640)
    img = np.full((h, w), 128, np.uint8)
    where = {0: (0.25, 0.7), 1: (0.75, 0.7), 13: (0.5, 0.3)}
    for tag_id, (fx, fy) in where.items():
        big = cv2.copyMakeBorder(d.generateImageMarker(tag_id, 60), 10, 10, 10, 10, cv2.BORDER_CONSTANT, value=255)
        small = cv2.resize(big, (side_px * 80 // 60,) * 2, interpolation=cv2.INTER_AREA)
        y, x = int(fy * h) - small.shape[0] // 2, int(fx * w) - small.shape[1] // 2
        img[y:y + small.shape[0], x:x + small.shape[1]] = small
    found = TagSampler(tags).detect(img)
    assert set(found) == {0, 1, 13}
    for tag_id, (fx, fy) in where.items():
        assert abs(found[tag_id][0] - fx * w) < 2 and abs(found[tag_id][1] - fy * h) < 2
    assert TagSampler(tags).detect(np.full((h, w), 128, np.uint8)) == {}
