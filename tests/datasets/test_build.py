"""build_dataset on the tiny virtual sessions: both exports read back against the steps and the source MP4s."""

from __future__ import annotations

import json
import tracemalloc
import zipfile
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
import zarr
from scipy.spatial.transform import Rotation

from umi_ops.datasets import (
    CropResize,
    DatasetConfig,
    DatasetInfo,
    VideoReadError,
    build_dataset,
    mirror_masks,
    mirror_swap,
    read_lerobot,
    read_replay_buffer,
)

Tables = tuple[pa.Table, pa.Table, pa.Table]


def _source_frames(path: str, wanted: set[int]) -> dict[int, np.ndarray]:
    out: dict[int, np.ndarray] = {}
    with av.open(path) as c:
        for k, f in enumerate(c.decode(c.streams.video[0])):
            if k in wanted:
                out[k] = f.to_ndarray(format="rgb24")
            if k >= max(wanted):
                break
    return out


def _per_robot(steps: pa.Table, eps: pa.Table, robot: int) -> dict[str, np.ndarray]:
    """Columns of one robot's steps, episodes in table order, steps in order."""
    parts = []
    for eid in eps.column("episode_id").to_pylist():
        s = steps.filter(pc.and_(pc.equal(steps["episode_id"], eid), pc.equal(steps["robot_idx"], robot)))
        parts.append(s.sort_by("step_idx"))
    t = pa.concat_tables(parts)
    return {c: t.column(c).to_numpy(zero_copy_only=False) for c in t.column_names}


@pytest.fixture(scope="module")
def single(single_tables: Tables, tmp_path_factory: pytest.TempPathFactory) -> tuple[DatasetInfo, Tables]:
    out = tmp_path_factory.mktemp("ds1") / "dataset"
    calls: list[tuple[int, int]] = []
    info = build_dataset(*single_tables, out, DatasetConfig(task="arrange the cup"),
                         progress=lambda d, t: calls.append((d, t)))
    assert calls == [(1, 3), (2, 3), (3, 3)]
    return info, single_tables


@pytest.fixture(scope="module")
def bimanual(bimanual_tables: Tables, tmp_path_factory: pytest.TempPathFactory) -> tuple[DatasetInfo, Tables]:
    out = tmp_path_factory.mktemp("ds2") / "dataset"
    return build_dataset(*bimanual_tables, out, DatasetConfig(image_width=96, image_height=64)), bimanual_tables


def _check_lowdim(rb: dict[str, Any], eps: pa.Table, steps: pa.Table, n_robots: int) -> None:
    data = rb["data"]
    n_steps = np.array(eps.column("n_steps").to_pylist())
    np.testing.assert_array_equal(rb["meta"]["episode_ends"], np.cumsum(n_steps))
    assert rb["meta"]["episode_ends"].dtype == np.int64
    starts = np.r_[0, np.cumsum(n_steps)[:-1]]
    for r in range(n_robots):
        s = _per_robot(steps, eps, r)
        pos = np.stack([s["tcp_x"], s["tcp_y"], s["tcp_z"]], axis=1)
        q = np.stack([s["tcp_qw"], s["tcp_qx"], s["tcp_qy"], s["tcp_qz"]], axis=1)
        got_pos = data[f"robot{r}_eef_pos"][:]
        assert got_pos.dtype == np.float32 and got_pos.shape == (len(pos), 3)
        np.testing.assert_allclose(got_pos, pos, atol=1e-6)
        rv = data[f"robot{r}_eef_rot_axis_angle"][:]
        assert rv.shape == (len(pos), 3)
        back = Rotation.from_rotvec(rv.astype(np.float64)).as_quat(scalar_first=True)
        np.testing.assert_allclose(np.abs(np.sum(back * q, axis=1)), 1.0, atol=1e-6)  # same rotation
        # continuous along each episode: consecutive vectors differ by about the true rotation between them
        rots = Rotation.from_quat(q, scalar_first=True)
        for a, n in zip(np.r_[0, np.cumsum(n_steps)[:-1]], n_steps, strict=True):
            jump = np.linalg.norm(np.diff(rv[a:a + n].astype(np.float64), axis=0), axis=1)
            true = (rots[a:a + n - 1].inv() * rots[a + 1:a + n]).magnitude()
            assert np.all(jump <= 2.0 * true + 1e-4), f"rotation vector jumps {jump.max():.2f} rad in an episode"
        w = data[f"robot{r}_gripper_width"][:]
        assert w.shape == (len(pos), 1)
        np.testing.assert_allclose(w[:, 0], s["gripper_width"], atol=1e-7)
        start, end = data[f"robot{r}_demo_start_pose"][:], data[f"robot{r}_demo_end_pose"][:]
        assert start.shape == end.shape == (len(pos), 6)
        for a, n in zip(starts, n_steps, strict=True):
            np.testing.assert_allclose(start[a:a + n], np.repeat(np.r_[pos[a], rv[a]][None], n, 0), atol=1e-6)
            np.testing.assert_allclose(end[a:a + n], np.repeat(np.r_[pos[a + n - 1], rv[a + n - 1]][None], n, 0),
                                       atol=1e-6)


def _check_lerobot(info: DatasetInfo, eps: pa.Table, steps: pa.Table, rb: dict[str, Any]) -> None:
    R = info.n_robots
    lr = read_lerobot(info.paths["lerobot"])
    n_steps = np.array(eps.column("n_steps").to_pylist())
    ends = np.cumsum(n_steps)
    assert lr.info["codebase_version"] == "v3.0"
    assert lr.info["fps"] == info.fps == 10
    assert lr.info["total_episodes"] == len(n_steps) and lr.info["total_frames"] == int(ends[-1])
    assert lr.info["splits"] == {"train": f"0:{len(n_steps)}"}
    assert lr.info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert lr.info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    feats = lr.info["features"]
    h, w = info.image_size
    assert feats["observation.state"]["shape"] == [7 * R] and feats["action"]["shape"] == [7 * R]
    assert len(feats["observation.state"]["names"]) == 7 * R
    assert lr.video_keys == [f"observation.images.camera{i}" for i in range(R)]
    for k in lr.video_keys:
        assert feats[k]["shape"] == [h, w, 3] and feats[k]["info"]["video.codec"] == "h264"
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert feats[k]["shape"] == [1]
    # Episodes: boundaries equal the replay buffer's.
    ep = lr.episodes.sort_by("episode_index")
    np.testing.assert_array_equal(ep["dataset_to_index"].to_numpy(), ends)
    np.testing.assert_array_equal(ep["dataset_from_index"].to_numpy(), np.r_[0, ends[:-1]])
    np.testing.assert_array_equal(ep["length"].to_numpy(), n_steps)
    assert ep["umi/episode_id"].to_pylist() == eps.column("episode_id").to_pylist()
    assert ep["tasks"].to_pylist() == [[lr.tasks["task"][0].as_py()]] * len(n_steps)
    for k in lr.video_keys:
        t0 = ep[f"videos/{k}/from_timestamp"].to_numpy()
        np.testing.assert_allclose(t0, np.r_[0, ends[:-1]] / 10)
        np.testing.assert_allclose(ep[f"videos/{k}/to_timestamp"].to_numpy(), ends / 10)
    # Frames: state from the steps, action = the next step's state.
    fr = lr.frames
    assert fr.num_rows == ends[-1]
    np.testing.assert_array_equal(fr["index"].to_numpy(), np.arange(ends[-1]))
    state = np.stack(fr["observation.state"].to_numpy(zero_copy_only=False))
    action = np.stack(fr["action"].to_numpy(zero_copy_only=False))
    data = rb["data"]
    for r in range(R):
        np.testing.assert_array_equal(state[:, 7 * r:7 * r + 3], data[f"robot{r}_eef_pos"][:])
        np.testing.assert_array_equal(state[:, 7 * r + 3:7 * r + 6], data[f"robot{r}_eef_rot_axis_angle"][:])
        np.testing.assert_array_equal(state[:, 7 * r + 6], data[f"robot{r}_gripper_width"][:, 0])
    for a, b in zip(np.r_[0, ends[:-1]], ends, strict=True):
        np.testing.assert_array_equal(action[a:b - 1], state[a + 1:b])
        np.testing.assert_array_equal(action[b - 1], state[b - 1])
        np.testing.assert_array_equal(fr["frame_index"].to_numpy()[a:b], np.arange(b - a))
        np.testing.assert_allclose(fr["timestamp"].to_numpy()[a:b], np.arange(b - a) / 10, atol=1e-6)
    # Stats: LeRobot's equal numpy on the frames.
    np.testing.assert_allclose(lr.stats["observation.state"]["mean"], state.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(lr.stats["observation.state"]["std"], state.std(0), rtol=1e-4, atol=1e-6)
    for key, q in (("q01", 0.01), ("q10", 0.10), ("q50", 0.50), ("q90", 0.90), ("q99", 0.99)):
        for feat, arr in (("observation.state", state), ("action", action)):
            np.testing.assert_allclose(lr.stats[feat][key], np.quantile(arr.astype(np.float64), q, axis=0),
                                       rtol=1e-6, atol=1e-7)
        assert f"stats/observation.state/{key}" in ep.column_names
        assert np.array(lr.stats[lr.video_keys[0]][key]).shape == (3, 1, 1)
    # rotations continuous along each episode (LeRobot policies treat them as plain vectors)
    for a, b in zip(np.r_[0, ends[:-1]], ends, strict=True):
        for r in range(R):
            for arr in (state, action):
                assert np.abs(np.diff(arr[a:b, 7 * r + 3:7 * r + 6], axis=0)).max(initial=0.0) < 0.5
    np.testing.assert_allclose(lr.stats["action"]["max"], action.max(0), rtol=1e-6)
    assert lr.stats["observation.state"]["count"] == [int(ends[-1])]
    assert np.array(lr.stats["observation.images.camera0"]["mean"]).shape == (3, 1, 1)
    tasks = pq.read_table(info.paths["lerobot"] / "meta" / "tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]


def _check_images(info: DatasetInfo, tables: Tables, rb: dict[str, Any], picks: list[int]) -> None:
    """The zarr image and the LeRobot video frame of a step match the source frame, resized."""
    eps, steps, videos_table = tables
    paths = dict(zip(videos_table["video_id"].to_pylist(), videos_table["path"].to_pylist(), strict=True))
    lr = read_lerobot(info.paths["lerobot"]) if "lerobot" in info.paths else None
    ends = rb["meta"]["episode_ends"]
    h, w = info.image_size
    videos = {}
    for r in range(info.n_robots):
        s = _per_robot(steps, eps, r)
        by_video: dict[str, set[int]] = {}
        for g in picks:
            by_video.setdefault(str(s["video_id"][g]), set()).add(int(s["frame_idx"][g]))
        for vid, frames in by_video.items():
            videos[vid] = _source_frames(paths[vid], frames)
        cam = rb["data"][f"camera{r}_rgb"]
        assert cam.shape == (int(ends[-1]), h, w, 3) and cam.chunks == (1, h, w, 3)
        for g in picks:
            src = videos[str(s["video_id"][g])][int(s["frame_idx"][g])]
            want = CropResize(src.shape[1], src.shape[0], w, h)(src).astype(int)
            z = cam[g].astype(int)
            assert np.abs(z - want).mean() < 2.5, f"zarr image of step {g} differs from its source frame"
            if lr is not None:
                e = int(np.searchsorted(ends, g, side="right"))
                k = g - (int(ends[e - 1]) if e else 0)
                v = lr.video_frame(e, k, camera=r).astype(int)
                assert v.shape == (h, w, 3)
                assert np.abs(v - want).mean() < 6.0, f"video frame {k} of episode {e} differs from its source"


def test_single_gripper_exports(single: tuple[DatasetInfo, Tables]) -> None:
    info, (eps, steps, videos) = single
    assert info.n_episodes == 3 and info.n_frames == sum(eps.column("n_steps").to_pylist())
    assert info.fps == 10 and info.n_robots == 1 and info.image_size == (224, 224)
    assert info.features["camera0_rgb"] == {"dtype": "uint8", "shape": [224, 224, 3]}
    assert set(info.paths) == {"root", "zarr", "zarr_zip", "lerobot", "stats", "episodes"}
    zgroup = json.loads((info.paths["zarr"] / ".zgroup").read_text())
    assert zgroup["zarr_format"] == 2
    zarray = json.loads((info.paths["zarr"] / "data" / "camera0_rgb" / ".zarray").read_text())
    assert zarray["compressor"]["id"] == "imagecodecs_jpeg" and zarray["chunks"] == [1, 224, 224, 3]
    rb = read_replay_buffer(info.paths["zarr"])
    assert set(rb["data"]) == {"camera0_rgb", "robot0_eef_pos", "robot0_eef_rot_axis_angle", "robot0_gripper_width",
                               "robot0_demo_start_pose", "robot0_demo_end_pose"}
    _check_lowdim(rb, eps, steps, 1)
    _check_lerobot(info, eps, steps, rb)
    ends = rb["meta"]["episode_ends"]
    _check_images(info, (eps, steps, videos), rb, [0, int(ends[0]) - 1, int(ends[0]), int(ends[-1]) - 1])
    # UMI-stream stats equal numpy on the arrays.
    stats = json.loads(info.paths["stats"].read_text())
    pos = rb["data"]["robot0_eef_pos"][:].astype(np.float64)
    np.testing.assert_allclose(stats["robot0_eef_pos"]["mean"], pos.mean(0), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(stats["robot0_eef_pos"]["std"], pos.std(0), rtol=1e-7)
    np.testing.assert_array_equal(stats["robot0_eef_pos"]["min"], pos.min(0))
    img = rb["data"]["camera0_rgb"][:].reshape(-1, 3) / 255.0  # JPEG-decoded; the stats are of the images before
    np.testing.assert_allclose(np.array(stats["camera0_rgb"]["mean"])[:, 0, 0], img.mean(0), atol=1e-3)
    np.testing.assert_allclose(np.array(stats["camera0_rgb"]["std"])[:, 0, 0], img.std(0), atol=2e-3)
    assert stats["camera0_rgb"]["count"] == [int(ends[-1])]
    ep_table = pq.read_table(info.paths["episodes"])
    assert ep_table["episode_id"].to_pylist() == eps["episode_id"].to_pylist()
    saved = json.loads((info.paths["root"] / "dataset_info.json").read_text())
    assert saved["n_frames"] == info.n_frames and saved["paths"]["zarr"] == "replay_buffer.zarr"


def test_zarr_zip_opens_as_umi_does(single: tuple[DatasetInfo, Tables]) -> None:
    """UMI's UmiDataset opens ``zarr.ZipStore(dataset_path, mode="r")`` and copies the group out of it: the zip
    holds the folder's files, uncompressed, keys at its root, and reads back the same arrays."""
    info, _ = single
    path = info.paths["zarr_zip"]
    assert path.name == "replay_buffer.zarr.zip"
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
        assert {zi.compress_type for zi in zf.infolist()} == {zipfile.ZIP_STORED}
    folder = info.paths["zarr"]
    assert sorted(names) == sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())
    assert ".zgroup" in names and "meta/episode_ends/.zarray" in names
    store = zarr.storage.ZipStore(path, mode="r")
    try:
        root = zarr.open_group(store=store, mode="r")
        ref = read_replay_buffer(folder)
        np.testing.assert_array_equal(root["meta"]["episode_ends"][:], ref["meta"]["episode_ends"])
        for key, arr in ref["data"].items():
            z = root["data"][key]
            assert z.shape == arr.shape and z.dtype == arr.dtype
            np.testing.assert_array_equal(z[:3], arr[:3])
    finally:
        store.close()


def test_bimanual_exports(bimanual: tuple[DatasetInfo, Tables]) -> None:
    info, (eps, steps, videos) = bimanual
    assert info.n_robots == 2 and info.n_episodes == 2 and info.image_size == (64, 96)
    rb = read_replay_buffer(info.paths["zarr"])
    for r in (0, 1):
        assert {f"camera{r}_rgb", f"robot{r}_eef_pos", f"robot{r}_demo_end_pose"} <= set(rb["data"])
    _check_lowdim(rb, eps, steps, 2)
    _check_lerobot(info, eps, steps, rb)
    ends = rb["meta"]["episode_ends"]
    _check_images(info, (eps, steps, videos), rb, [1, int(ends[0]) + 2, int(ends[-1]) - 1])
    assert not np.array_equal(rb["data"]["camera0_rgb"][3], rb["data"]["camera1_rgb"][3])


def test_mirror_swap_lossless_zarr_only(single_tables: Tables, tmp_path: Path) -> None:
    eps, steps, videos = single_tables
    cfg = DatasetConfig(image_width=120, image_height=96, mirror_swap=True, export_lerobot=False,
                        zarr_image_codec="blosc", write_batch=7)
    info = build_dataset(eps.slice(1, 1), steps, videos, tmp_path / "ds", cfg)
    assert set(info.paths) == {"root", "zarr", "zarr_zip", "stats", "episodes"}
    rb = read_replay_buffer(info.paths["zarr"])
    s = steps.filter(pc.equal(steps["episode_id"], eps["episode_id"][1])).sort_by("step_idx")
    frames = s["frame_idx"].to_pylist()
    path = videos.filter(pc.equal(videos["video_id"], s["video_id"][0]))["path"][0].as_py()
    src = _source_frames(path, {frames[0], frames[-1]})
    ml, mr = mirror_masks(96, 120)
    for k in (0, len(frames) - 1):
        f = src[frames[k]]
        want = mirror_swap(CropResize(f.shape[1], f.shape[0], 120, 96)(f), ml, mr)
        np.testing.assert_array_equal(rb["data"]["camera0_rgb"][k], want)
    stats = json.loads(info.paths["stats"].read_text())["camera0_rgb"]  # lossless: exactly numpy's
    img = rb["data"]["camera0_rgb"][:].reshape(-1, 3) / 255.0
    np.testing.assert_allclose(np.array(stats["mean"])[:, 0, 0], img.mean(0), rtol=1e-9)
    np.testing.assert_allclose(np.array(stats["std"])[:, 0, 0], img.std(0), rtol=1e-7)
    np.testing.assert_allclose(np.array(stats["min"])[:, 0, 0], img.min(0))


def test_interrupted_build_leaves_the_previous_dataset(single_tables: Tables, tmp_path: Path) -> None:
    eps, steps, videos = single_tables
    out = tmp_path / "ds"
    cfg = DatasetConfig(image_width=64, image_height=64)
    build_dataset(eps.slice(0, 1), steps, videos, out, cfg)
    before = sorted((p.relative_to(out), p.stat().st_size) for p in out.rglob("*") if p.is_file())

    def boom(done: int, total: int) -> None:
        if done == 2:
            raise RuntimeError("injected failure")

    with pytest.raises(RuntimeError, match="injected"):
        build_dataset(eps, steps, videos, out, cfg, progress=boom)
    after = sorted((p.relative_to(out), p.stat().st_size) for p in out.rglob("*") if p.is_file())
    assert after == before
    assert read_replay_buffer(out / "replay_buffer.zarr")["meta"]["episode_ends"].tolist() == [eps["n_steps"][0].as_py()]
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]  # no temporary folder left behind
    info = build_dataset(eps, steps, videos, out, cfg)  # a complete build replaces it
    assert read_lerobot(out / "lerobot").info["total_episodes"] == 3 == info.n_episodes
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]


def test_errors_name_the_file_and_the_reason(single_tables: Tables, tmp_path: Path) -> None:
    eps, steps, videos = single_tables
    one = eps.slice(0, 1)
    cfg = DatasetConfig(image_width=32, image_height=32)
    missing = videos.set_column(videos.schema.get_field_index("path"), "path",
                                pa.array([str(tmp_path / "nope.MP4")] * videos.num_rows))
    with pytest.raises(VideoReadError, match=r"nope\.MP4: video file .* not found"):
        build_dataset(one, steps, missing, tmp_path / "a", cfg)
    late = steps.set_column(steps.schema.get_field_index("frame_idx"), "frame_idx",
                            pc.add(steps["frame_idx"], pa.scalar(100_000, pa.int32())))
    with pytest.raises(VideoReadError, match=r"GH0\d+\.MP4: frame 10\d+ requested, but the video has only \d+ frames"):
        build_dataset(one, late, videos, tmp_path / "b", cfg)
    with pytest.raises(ValueError, match="no rows in the steps table"):
        build_dataset(one, steps.slice(0, 0), videos, tmp_path / "c", cfg)
    bad = eps.set_column(eps.schema.get_field_index("valid"), "valid", pa.array([False] * eps.num_rows))
    with pytest.raises(ValueError, match="not valid"):
        build_dataset(bad, steps, videos, tmp_path / "d", cfg)
    with pytest.raises(ValueError, match="fps must be"):
        DatasetConfig(fps=0)
    assert not any(tmp_path.iterdir())


def test_memory_does_not_grow_with_episodes(single_tables: Tables, tmp_path: Path) -> None:
    """Peak traced memory of 6 episodes stays near that of 2 (the same source video reused)."""
    eps, steps, videos = single_tables
    base = eps.slice(0, 1)
    cfg = DatasetConfig(image_width=64, image_height=64)

    def repeated(n: int) -> tuple[pa.Table, pa.Table]:
        e_rows, s_parts = [], []
        for k in range(n):
            e = base.to_pylist()[0] | {"episode_id": f"rep{k}"}
            e_rows.append(e)
            s = steps.filter(pc.equal(steps["episode_id"], base["episode_id"][0]))
            s_parts.append(s.set_column(0, "episode_id", pa.array([f"rep{k}"] * s.num_rows)))
        return pa.Table.from_pylist(e_rows, schema=eps.schema), pa.concat_tables(s_parts)

    peaks = []
    for n in (2, 6):
        e, s = repeated(n)
        tracemalloc.start()
        build_dataset(e, s, videos, tmp_path / f"ds{n}", cfg)
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    assert peaks[1] < 1.3 * peaks[0] + 2_000_000, f"peak {peaks[1]} B for 6 episodes vs {peaks[0]} B for 2"
