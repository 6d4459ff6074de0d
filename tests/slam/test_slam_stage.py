"""The SLAM stage on a small virtual session: map, localization, determinism, failures."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from umi_ops.ingest.registry import scan_raw_videos
from umi_ops.ingest.videos import ingest_scene
from umi_ops.slam.evaluate import trajectory_errors
from umi_ops.slam.stage import localize_scene, map_scene


@pytest.fixture(scope="module")
def ingested(slam_session):
    scene_dir = slam_session.scene_dir
    res = ingest_scene(scene_dir, scan_raw_videos(scene_dir))
    return scene_dir, res


@pytest.fixture(scope="module")
def mapped(ingested, tmp_path_factory: pytest.TempPathFactory):
    scene_dir, res = ingested
    out = tmp_path_factory.mktemp("slam_out")
    m = map_scene("slam", scene_dir, res.videos, res.frames, res.imu, out / "map", work_root=out)
    return out, m


def test_map_is_metric_and_gravity_aligned(mapped) -> None:
    out, m = mapped
    s = m["map_summary"].to_pylist()[0]
    assert s["status"] == "ok", s["reason"]
    assert s["n_registered"] >= 0.8 * s["n_keyframes"] and s["n_points"] > 300
    assert s["reprojection_px"] < 1.0 and s["tag_views"] >= 2
    assert s["gravity_angle_deg"] is not None and s["gravity_angle_deg"] < 3.0
    assert (out / "map" / "colmap" / "points3D.bin").exists() and (out / "map" / "keyframes.npz").exists()
    kf = m["keyframes"]
    assert kf.num_rows == s["n_keyframes"] and all(kf.column("registered").to_pylist()[: s["n_registered"]])


def test_demo_localized_against_ground_truth_and_deterministic(ingested, mapped) -> None:
    scene_dir, res = ingested
    out, m = mapped
    loc = localize_scene("slam", scene_dir, res.videos, res.frames, res.imu, m["map_summary"], out / "csv")
    loc2 = localize_scene("slam", scene_dir, res.videos, res.frames, res.imu, m["map_summary"], out / "csv2")
    traj = loc["trajectories"]
    assert traj.equals(loc2["trajectories"])  # same input, same trajectories
    demo = next(r for r in res.videos.to_pylist() if r["role"] == "demo")
    assert traj.num_rows == demo["n_frames"]  # every frame has a row
    states = traj.column("state").to_pylist()
    assert set(states) <= {"tracked", "inertial", "lost"}
    assert (states.count("tracked") + states.count("inertial")) / len(states) > 0.6
    lost = np.array([s == "lost" for s in states])
    assert np.isnan(np.array(traj.column("tcp_x").to_numpy(zero_copy_only=False), dtype=float)[lost]).all()
    (err,) = trajectory_errors(scene_dir, res.videos, traj)
    pos, rot = err.mean()
    assert pos < 0.02 and rot < 1.5  # a 6 s map at 320x240; the benchmark measures the default session
    row = loc["localization"].to_pylist()[0]
    assert row["status"] == "ok" and row["tracked"] == states.count("tracked")
    csv = Path(row["csv_path"]).read_text().strip().split("\n")
    assert csv[0].startswith("frame_idx,timestamp,state,is_lost") and len(csv) == len(states) + 1


def test_unreadable_demo_is_all_lost_with_a_reason(ingested, mapped, tmp_path: Path) -> None:
    scene_dir, res = ingested
    _, m = mapped
    rows = res.videos.to_pylist()
    for r in rows:
        if r["role"] == "demo":
            broken = tmp_path / "broken.MP4"
            broken.write_bytes(Path(r["path"]).read_bytes()[:1000])
            r["path"] = r["work_path"] = str(broken)  # the file the stage decodes
    videos = pa.Table.from_pylist(rows, schema=res.videos.schema)
    loc = localize_scene("slam", scene_dir, videos, res.frames, res.imu, m["map_summary"], tmp_path / "csv",
                         config=None)
    row = loc["localization"].to_pylist()[0]
    assert row["status"] == "failed" and row["reason"] and row["lost"] == row["n_frames"]
    assert set(loc["trajectories"].column("state").to_pylist()) == {"lost"}


def test_scene_without_mapping_video_says_why(ingested, tmp_path: Path) -> None:
    scene_dir, res = ingested
    rows = [{**r, "role": "demo" if r["role"] == "mapping" else r["role"]} for r in res.videos.to_pylist()]
    videos = pa.Table.from_pylist(rows, schema=res.videos.schema)
    m = map_scene("slam", scene_dir, videos, res.frames, res.imu, tmp_path / "map")
    s = m["map_summary"].to_pylist()[0]
    assert s["status"] == "failed" and "no usable mapping video" in s["reason"]
    loc = localize_scene("slam", scene_dir, videos, res.frames, res.imu, m["map_summary"], tmp_path / "csv",
                         config=None)
    assert all("no map" in r["reason"] for r in loc["localization"].to_pylist())


def test_mapping_without_tag_says_why(ingested, tmp_path: Path) -> None:
    from umi_ops.config import TagConfig
    from umi_ops.slam.stage import SlamConfig

    scene_dir, res = ingested
    cfg = SlamConfig(tags=TagConfig(table_tag_id=21))  # a tag the scene does not have
    m = map_scene("slam", scene_dir, res.videos, res.frames, res.imu, tmp_path / "map", config=cfg,
                  work_root=tmp_path)
    s = m["map_summary"].to_pylist()[0]
    assert s["status"] == "failed" and "table tag (id 21)" in s["reason"]
    assert not (tmp_path / "map").exists()
    shutil.rmtree(tmp_path, ignore_errors=True)


def test_scene_without_a_mask_file_learns_the_gripper(ingested, tmp_path: Path) -> None:
    """No slam_mask.png: the static pixels (the gripper) are excluded, learned from the videos."""
    import cv2

    from umi_ops.slam.features import learn_static_mask

    scene_dir, res = ingested
    paths = [Path(r["path"]) for r in res.videos.to_pylist() if r["role"] in ("mapping", "demo")]
    learned = learn_static_mask(paths, (240, 320)) > 127
    truth = cv2.imread(str(scene_dir / "masks" / "mask_gripper_only.png"), cv2.IMREAD_GRAYSCALE)
    truth = cv2.resize(truth, (320, 240), interpolation=cv2.INTER_NEAREST) > 127
    lens = cv2.resize(cv2.imread(str(scene_dir / "masks" / "mask_lens.png"), cv2.IMREAD_GRAYSCALE), (320, 240),
                      interpolation=cv2.INTER_NEAREST) > 127
    assert (learned & truth).sum() / truth.sum() > 0.7  # most of the gripper
    assert (learned & lens & ~truth).sum() / (lens & ~truth).sum() < 0.35  # most of the world stays usable
