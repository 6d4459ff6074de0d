"""The LeRobot v3.0 export checked against LeRobot's published schema, without importing lerobot.

Facts from ``huggingface/lerobot`` at tag v0.4.4 (8fff0fde7c79, codebase_version "v3.0"), checked
again on main 7427f31801f9 (0.6.2.dev, where ``utils.py`` is split into ``io_utils.py``,
``feature_utils.py``, ``dataset_metadata.py`` and ``dataset_reader.py``); paths below are v0.4.4's:

- ``datasets/utils.py``: ``INFO_PATH``, ``STATS_PATH``, ``DEFAULT_DATA_PATH``, ``DEFAULT_VIDEO_PATH``,
  ``DEFAULT_EPISODES_PATH``, ``DEFAULT_TASKS_PATH``; ``DEFAULT_FEATURES`` (timestamp float32, the four
  indices int64, all shape (1,)); ``create_empty_dataset_info`` (the info.json keys; main's
  ``DatasetInfo.from_dict`` warns on any other key); ``load_nested_dataset``
  (``sorted(dir.glob("*/*.parquet"))`` through ``datasets.Dataset.from_parquet(features=...)``, which
  casts every file to the features: a column that is no feature fails the cast, a feature without a
  column reads as nulls, so the column set must be exactly the non-video features);
  ``get_hf_features_from_features`` (shape (1,) -> ``Value(dtype)``, (n,) -> ``Sequence(length=n)``);
  ``load_tasks`` (``pd.read_parquet``: the task strings are the pandas index, ``task_index`` the one
  column); ``load_episodes`` (every column but ``stats/*``).
- ``datasets/lerobot_dataset.py``: ``meta.episodes[ep_idx]`` and ``hf_dataset[idx]`` are positional and
  ``item["index"]`` is used as a row number, so the rows are in ``episode_index`` / ``index`` order;
  ``get_data_file_path`` / ``get_video_file_path`` format the templates with ``chunk_index``, ``file_index``
  (and ``video_key``) from the episode row; ``_query_videos`` decodes at ``from_timestamp + timestamp``
  within ``tolerance_s`` (1e-4 s by default); ``item["task"] = meta.tasks.iloc[task_index].name``;
  ``_save_episode_data`` / ``_save_episode_video`` / ``_save_episode_metadata`` (the episode columns).
- ``datasets/compute_stats.py``: min, max, mean, std, count and ``q01 q10 q50 q90 q99``
  (``DEFAULT_QUANTILES``) per feature, ``count`` of shape (1,), image stats (3, 1, 1) in [0, 1]
  (``_validate_stat_value``); per-episode stats as ``stats/<feature>/<stat>`` episode columns.
- ``datasets/video_utils.py``: ``get_video_info`` (the ``info`` block of a video feature),
  ``decode_video_frames_torchcodec`` (frame ``round(ts * average_fps)``, then the tolerance check).

Two exports are checked: ``build_dataset`` on the tiny session (the real pipeline) and a
``LeRobotWriter`` fed noise with files small enough that data and video files roll over into new
chunks. A last test breaks an export in memory and expects each check to notice.
"""

from __future__ import annotations

import copy
import itertools
import json
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from umi_ops.datasets import DatasetConfig, build_dataset
from umi_ops.datasets.lerobot_export import LeRobotWriter
from umi_ops.datasets.stats import ImageStats

# --- LeRobot's published layout (v0.4.4 src/lerobot/datasets/utils.py) ------------------------------------
CODEBASE_VERSION = "v3.0"
DEFAULT_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DEFAULT_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
DEFAULT_EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DEFAULT_TASKS_PATH = "meta/tasks.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
DEFAULT_FEATURES = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64",
                    "index": "int64", "task_index": "int64"}
# create_empty_dataset_info (0.4) writes these; DatasetInfo (main) knows these plus the optional "tools".
INFO_KEYS = {"codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size",
             "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits", "data_path", "video_path",
             "features"}
INFO_INT_KEYS = ("fps", "total_episodes", "total_frames", "total_tasks", "chunks_size",
                 "data_files_size_in_mb", "video_files_size_in_mb")
# get_video_info + get_audio_info (video_utils.py), for a stream without audio.
VIDEO_INFO_KEYS = {"video.height", "video.width", "video.codec", "video.pix_fmt", "video.is_depth_map",
                   "video.fps", "video.channels", "has_audio"}
# compute_stats.DEFAULT_QUANTILES, named as _compute_basic_stats names them
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
STAT_KEYS = ("min", "max", "mean", "std", "count", *QUANTILES)
TOLERANCE_S = 1e-4  # LeRobotDataset(tolerance_s=1e-4)

# --- tolerances of the numpy comparisons (the data are float32, the stats float64) -------------------------
RTOL, ATOL = 1e-6, 1e-7


@dataclass(frozen=True)
class Export:
    """A LeRobot folder read as LeRobot reads it: ``meta/episodes`` and ``data`` files concatenated in sorted
    path order, with the file each row came from."""

    root: Path
    info: dict[str, Any]
    stats: dict[str, Any]
    tasks: pa.Table
    episodes: pa.Table
    episode_files: list[str]  # per episode row, relative to root
    data: pa.Table
    data_files: list[str]  # per frame row, relative to root
    schemas: dict[str, pa.Schema]  # per parquet file, relative to root

    @property
    def fps(self) -> int:
        return int(self.info["fps"])

    @property
    def features(self) -> dict[str, dict[str, Any]]:
        return dict(self.info["features"])

    @property
    def video_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if f["dtype"] == "video"]

    def column(self, name: str) -> np.ndarray:
        """An episode column as numpy."""
        return np.asarray(self.episodes[name].to_numpy(zero_copy_only=False))

    def frames(self, key: str) -> np.ndarray:
        """A data column as float64 (rows, *shape); scalars as (rows, 1)."""
        col = self.data[key]
        if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type):
            return np.stack(col.to_numpy(zero_copy_only=False)).astype(np.float64)
        return np.asarray(col.to_numpy(), dtype=np.float64).reshape(-1, 1)


def _read_nested(root: Path, folder: str) -> tuple[pa.Table, list[str], dict[str, pa.Schema]]:
    paths = sorted((root / folder).glob("*/*.parquet"))  # load_nested_dataset's order
    assert paths, f"{root / folder}: no */*.parquet files"
    tables = [pq.read_table(p) for p in paths]
    rel = [p.relative_to(root).as_posix() for p in paths]
    names = [r for r, t in zip(rel, tables, strict=True) for _ in range(t.num_rows)]
    return pa.concat_tables(tables), names, {r: t.schema for r, t in zip(rel, tables, strict=True)}


def load_export(root: Path) -> Export:
    info = json.loads((root / INFO_PATH).read_text())
    stats = json.loads((root / STATS_PATH).read_text())
    episodes, ep_files, ep_schemas = _read_nested(root, "meta/episodes")
    data, data_files, data_schemas = _read_nested(root, "data")
    tasks = pq.read_table(root / DEFAULT_TASKS_PATH)
    return Export(root, info, stats, tasks, episodes, ep_files, data, data_files, ep_schemas | data_schemas)


def _is_image(ft: dict[str, Any]) -> bool:
    return ft["dtype"] in ("image", "video")


def _arrow_type(dtype: str) -> pa.DataType:
    return pa.string() if dtype == "string" else pa.from_numpy_dtype(np.dtype(dtype))


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


# --- the checks (each raises AssertionError naming what LeRobot would trip on) -----------------------------
def check_info(ex: Export) -> None:
    info = ex.info
    assert info["codebase_version"] == CODEBASE_VERSION
    assert INFO_KEYS <= set(info), f"info.json lacks {INFO_KEYS - set(info)}"
    unknown = set(info) - INFO_KEYS - {"tools"}
    assert not unknown, f"keys LeRobot's DatasetInfo does not know: {unknown}"
    for k in INFO_INT_KEYS:
        assert _is_int(info[k]), f"info.json {k} must be an int, got {info[k]!r}"
    for k in ("fps", "chunks_size", "data_files_size_in_mb", "video_files_size_in_mb"):
        assert info[k] > 0, f"info.json {k} must be > 0, got {info[k]}"
    assert info["robot_type"] is None or isinstance(info["robot_type"], str)
    assert info["total_episodes"] == ex.episodes.num_rows and info["total_frames"] == ex.data.num_rows
    assert info["total_tasks"] == ex.tasks.num_rows
    assert info["splits"] == {"train": f"0:{info['total_episodes']}"}
    assert info["data_path"] == DEFAULT_DATA_PATH and info["video_path"] == DEFAULT_VIDEO_PATH
    info["data_path"].format(chunk_index=0, file_index=0)  # only the keys get_data_file_path passes
    info["video_path"].format(video_key="k", chunk_index=0, file_index=0)

    feats = ex.features
    for key, dtype in DEFAULT_FEATURES.items():
        assert key in feats, f"feature {key} (DEFAULT_FEATURES) missing"
        assert feats[key]["dtype"] == dtype and list(feats[key]["shape"]) == [1], f"{key}: {feats[key]}"
    for key, ft in feats.items():
        assert "/" not in key, f"feature names must not contain '/' (_validate_feature_names): {key}"
        assert {"dtype", "shape", "names"} <= set(ft), f"{key}: {sorted(ft)}"
        shape = ft["shape"]
        assert isinstance(shape, list) and shape, f"{key}: shape {shape}"
        assert all(_is_int(s) and s > 0 for s in shape), f"{key}: shape {shape}"
        if _is_image(ft):
            # dataset_to_policy_features: 3 dims, names[2] "channels" -> transposed to (c, h, w)
            assert len(shape) == 3 and shape[2] == 3, f"{key}: shape {shape}"
            assert ft["names"] == ["height", "width", "channels"], f"{key}: names {ft['names']}"
        else:
            _arrow_type(ft["dtype"])  # a numpy dtype string (is_valid_numpy_dtype_string) or "string"
            assert len(shape) == 1, f"{key}: only 1-D features are exported, got {shape}"
            names = ft["names"]
            assert names is None or (len(names) == shape[0] and all(isinstance(n, str) for n in names)), key
    for key in ex.video_keys:
        ft = feats[key]
        vi = ft.get("info")
        assert isinstance(vi, dict) and VIDEO_INFO_KEYS <= set(vi), f"{key}: video info {vi}"
        h, w, c = ft["shape"]
        assert (vi["video.height"], vi["video.width"], vi["video.channels"]) == (h, w, c)
        assert vi["video.fps"] == info["fps"], f"{key}: video.fps {vi['video.fps']}, fps {info['fps']}"
        assert vi["video.is_depth_map"] is False and vi["has_audio"] is False


def check_files(ex: Export) -> None:
    """Every template resolves to an existing file for every episode, and every file is some episode's."""
    info, ep = ex.info, ex.episodes.to_pylist()
    used = set()
    for row in ep:
        e = row["episode_index"]
        p = info["data_path"].format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
        assert (ex.root / p).is_file(), f"episode {e}: {p} missing"
        used.add(p)
        for key in ex.video_keys:
            p = info["video_path"].format(video_key=key, chunk_index=row[f"videos/{key}/chunk_index"],
                                          file_index=row[f"videos/{key}/file_index"])
            assert (ex.root / p).is_file(), f"episode {e}: {p} missing"
            used.add(p)
        p = DEFAULT_EPISODES_PATH.format(chunk_index=row["meta/episodes/chunk_index"],
                                         file_index=row["meta/episodes/file_index"])
        assert ex.episode_files[e] == p, f"episode {e} is in {ex.episode_files[e]}, its row says {p}"
    on_disk = {p.relative_to(ex.root).as_posix() for d in ("data", "videos") for p in (ex.root / d).rglob("*")
               if p.is_file()}
    assert on_disk == used, f"files no episode points to: {sorted(on_disk - used)}"
    pattern = re.compile(r"chunk-\d{3,}/file-\d{3,}\.(parquet|mp4)$")
    assert all(pattern.search(p) for p in on_disk | set(ex.episode_files))


def check_data(ex: Export) -> None:
    """Column set and Arrow types as ``Dataset.from_parquet(features=get_hf_features_from_features(...))``
    casts them; rows in ``index`` order, episodes contiguous, timestamps = frame_index / fps."""
    feats = {k: f for k, f in ex.features.items() if f["dtype"] != "video"}
    for name, schema in ex.schemas.items():
        if not name.startswith("data/"):
            continue
        assert set(schema.names) == set(feats), (f"{name}: columns {sorted(schema.names)}, non-video "
                                                 f"features {sorted(feats)} (from_parquet casts to those)")
        for key, ft in feats.items():
            typ, want = schema.field(key).type, _arrow_type(ft["dtype"])
            if ft["shape"] == [1]:
                assert typ == want, f"{name}: {key} is {typ}, Value({ft['dtype']!r}) needs {want}"
            else:
                n = ft["shape"][0]
                ok = (pa.types.is_fixed_size_list(typ) and typ.list_size == n) or pa.types.is_list(typ)
                assert ok, f"{name}: {key} is {typ}, Sequence(length={n}) needs a list of {n}"
                assert typ.value_type == want, f"{name}: {key} holds {typ.value_type}, not {want}"
    for key, ft in feats.items():
        if ft["shape"] != [1]:
            lengths = pc.list_value_length(ex.data[key]).to_numpy()
            assert (lengths == ft["shape"][0]).all(), f"{key}: rows of length {set(lengths.tolist())}"

    n = ex.data.num_rows
    np.testing.assert_array_equal(ex.data["index"].to_numpy(), np.arange(n), err_msg="index != row number")
    frm, to, length = ex.column("dataset_from_index"), ex.column("dataset_to_index"), ex.column("length")
    assert frm[0] == 0 and to[-1] == n and (frm[1:] == to[:-1]).all(), "episodes do not tile the data rows"
    np.testing.assert_array_equal(to - frm, length)
    assert (length > 0).all()
    ep_idx = ex.data["episode_index"].to_numpy()
    fi = ex.data["frame_index"].to_numpy()
    ts = ex.data["timestamp"].to_numpy()
    task_names = ex.tasks["task"].to_pylist()
    task_idx = ex.data["task_index"].to_numpy()
    assert ((0 <= task_idx) & (task_idx < len(task_names))).all()
    for row in ex.episodes.to_pylist():
        e, a, b = row["episode_index"], row["dataset_from_index"], row["dataset_to_index"]
        assert (ep_idx[a:b] == e).all(), f"rows {a}:{b} are not all episode {e}"
        np.testing.assert_array_equal(fi[a:b], np.arange(b - a), err_msg=f"episode {e}: frame_index")
        err = np.abs(ts[a:b].astype(np.float64) - fi[a:b] / ex.fps).max()
        assert err < TOLERANCE_S, f"episode {e}: timestamp off frame_index / fps by {err:.2e} s"
        want = ex.info["data_path"].format(chunk_index=row["data/chunk_index"],
                                           file_index=row["data/file_index"])
        got = set(ex.data_files[a:b])
        assert got == {want}, f"episode {e}: rows in {got}, its row says {want}"
        assert {task_names[t] for t in task_idx[a:b]} == set(row["tasks"]), f"episode {e}: tasks"


def check_tasks(ex: Export) -> None:
    """``pd.read_parquet("meta/tasks.parquet")`` (load_tasks) must give the task strings as the index and one
    column ``task_index`` with ``tasks.iloc[i].name`` the task of index ``i``; checked the way pyarrow's
    ``pandas_compat.table_to_dataframe`` rebuilds the frame (pandas is not installed here)."""
    t = ex.tasks
    raw = (t.schema.metadata or {}).get(b"pandas")
    assert raw is not None, "tasks.parquet has no pandas metadata: pd.read_parquet would give a RangeIndex"
    meta = json.loads(raw)
    index_cols = meta["index_columns"]
    assert len(index_cols) == 1 and isinstance(index_cols[0], str), f"index_columns {index_cols}"
    by_field = {c.get("field_name", c["name"]): c for c in meta["columns"]}
    assert index_cols[0] in by_field and index_cols[0] in t.schema.names, "the index column is not described"
    assert by_field[index_cols[0]]["name"] == "task", "the index is not named 'task' (as main's load_tasks)"
    assert pa.types.is_string(t.schema.field(index_cols[0]).type) or pa.types.is_large_string(
        t.schema.field(index_cols[0]).type)
    assert [c for c in t.schema.names if c != index_cols[0]] == ["task_index"], t.schema.names
    assert pa.types.is_integer(t.schema.field("task_index").type)
    names = t[index_cols[0]].to_pylist()
    assert len(set(names)) == len(names) and all(names), f"tasks not unique and non-empty: {names}"
    np.testing.assert_array_equal(t["task_index"].to_numpy(), np.arange(t.num_rows),
                                  err_msg="tasks.iloc[task_index] must be the task of task_index")


def check_episodes(ex: Export) -> None:
    cols: dict[str, Any] = {
        "episode_index": pa.types.is_integer, "length": pa.types.is_integer,
        "data/chunk_index": pa.types.is_integer, "data/file_index": pa.types.is_integer,
        "dataset_from_index": pa.types.is_integer, "dataset_to_index": pa.types.is_integer,
        "meta/episodes/chunk_index": pa.types.is_integer, "meta/episodes/file_index": pa.types.is_integer,
        "tasks": lambda t: pa.types.is_list(t) and pa.types.is_string(t.value_type),
    }
    for key in ex.video_keys:
        cols |= {f"videos/{key}/chunk_index": pa.types.is_integer,
                 f"videos/{key}/file_index": pa.types.is_integer,
                 f"videos/{key}/from_timestamp": pa.types.is_floating,
                 f"videos/{key}/to_timestamp": pa.types.is_floating}
    schemas = {n: s for n, s in ex.schemas.items() if n.startswith("meta/episodes/")}
    assert len({s.remove_metadata() for s in schemas.values()}) == 1, "episode files with different schemas"
    schema = ex.episodes.schema
    for name, ok in cols.items():
        assert name in schema.names, f"episodes lack {name}"
        assert ok(schema.field(name).type), f"episodes {name} is {schema.field(name).type}"
    np.testing.assert_array_equal(ex.column("episode_index"), np.arange(ex.episodes.num_rows),
                                  err_msg="meta.episodes[ep_idx] is positional: rows in episode order")
    for name in schema.names:
        if name.startswith("stats/"):
            parts = name.split("/")
            assert len(parts) == 3 and parts[1] in ex.features and parts[2] in STAT_KEYS, name
    for key, ft in ex.features.items():
        if ft["dtype"] == "string":
            continue
        for stat in STAT_KEYS:
            assert f"stats/{key}/{stat}" in schema.names, f"episodes lack stats/{key}/{stat}"


def _expected_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """numpy's statistics of samples ``x`` (rows, d)."""
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0)}
    return out | {k: np.quantile(x, q, axis=0) for k, q in QUANTILES.items()}


def _check_stat_block(where: str, block: dict[str, Any], ft: dict[str, Any], count_ok: Any,
                      samples: np.ndarray | None) -> None:
    shape = (3, 1, 1) if _is_image(ft) else tuple(ft["shape"])
    missing = set(STAT_KEYS) - set(block)
    assert not missing, f"{where}: no {sorted(missing)}"
    count = np.asarray(block["count"])
    assert count.shape == (1,) and np.issubdtype(count.dtype, np.integer), f"{where}: count {block['count']}"
    assert count_ok(int(count[0])), f"{where}: count {int(count[0])}"
    vals = {k: np.asarray(block[k], dtype=np.float64) for k in STAT_KEYS if k != "count"}
    for k, v in vals.items():
        assert v.shape == shape, f"{where}: {k} has shape {v.shape}, expected {shape}"
        assert np.isfinite(v).all(), f"{where}: {k} not finite"
    order = [vals[k] for k in ("min", "q01", "q10", "q50", "q90", "q99", "max")]
    for lo, hi in itertools.pairwise(order):
        assert (lo <= hi + 1e-12).all(), f"{where}: min <= q01 <= ... <= q99 <= max violated"
    assert (vals["std"] >= 0).all()
    if _is_image(ft):
        assert all(((0 <= v) & (v <= 1)).all() for v in vals.values()), f"{where}: image stats outside [0, 1]"
    if samples is not None:
        for k, want in _expected_stats(samples).items():
            np.testing.assert_allclose(vals[k], want.reshape(shape), rtol=RTOL, atol=ATOL,
                                       err_msg=f"{where}: {k}")


def check_stats(ex: Export) -> None:
    """meta/stats.json: every non-string feature, LeRobot's keys and shapes; the non-image ones equal numpy
    (linear quantiles) on the data rows."""
    feats = {k: f for k, f in ex.features.items() if f["dtype"] != "string"}
    assert set(ex.stats) == set(feats), f"stats for {sorted(ex.stats)}, features {sorted(feats)}"
    n = ex.data.num_rows
    for key, ft in feats.items():
        count_ok = (lambda c: 0 < c <= n) if _is_image(ft) else (lambda c: c == n)
        _check_stat_block(f"stats.json {key}", ex.stats[key], ft, count_ok,
                          None if _is_image(ft) else ex.frames(key))


def check_episode_stats(ex: Export) -> None:
    """The ``stats/<feature>/<stat>`` columns: per episode, the same layout, equal numpy on its rows."""
    feats = {k: f for k, f in ex.features.items() if f["dtype"] != "string"}
    frames = {k: ex.frames(k) for k, f in feats.items() if not _is_image(f)}
    for row in ex.episodes.to_pylist():
        e, a, b = row["episode_index"], row["dataset_from_index"], row["dataset_to_index"]
        for key, ft in feats.items():
            block = {s: row[f"stats/{key}/{s}"] for s in STAT_KEYS}
            count_ok = (lambda c, m=b - a: 0 < c <= m) if _is_image(ft) else (lambda c, m=b - a: c == m)
            _check_stat_block(f"episode {e} stats/{key}", block, ft, count_ok,
                              None if _is_image(ft) else frames[key][a:b])


def check_videos(ex: Export) -> None:
    """Each video file holds its episodes back to back from 0 s; LeRobot's lookups of every frame
    (``from_timestamp + timestamp``, torchcodec's ``round(ts * average_fps)``) land on a frame within
    ``tolerance_s``; the info block is what ``get_video_info`` reads off the stream."""
    ts = ex.data["timestamp"].to_numpy().astype(np.float64)
    for key in ex.video_keys:
        vi = ex.features[key]["info"]
        by_file: dict[str, list[dict[str, Any]]] = {}
        for row in ex.episodes.to_pylist():
            p = ex.info["video_path"].format(video_key=key, chunk_index=row[f"videos/{key}/chunk_index"],
                                             file_index=row[f"videos/{key}/file_index"])
            by_file.setdefault(p, []).append(row)
        for path, rows in by_file.items():
            with av.open(str(ex.root / path)) as c:
                assert not c.streams.audio, f"{path}: has audio, info says has_audio False"
                s = c.streams.video[0]
                got = {"video.height": s.height, "video.width": s.width,
                       "video.codec": s.codec.canonical_name, "video.pix_fmt": s.pix_fmt,
                       "video.fps": int(s.base_rate)}
                assert got == {k: vi[k] for k in got}, f"{path}: stream {got}, info.json {vi}"
                assert s.average_rate == ex.fps, f"{path}: average fps {s.average_rate} (torchcodec's)"
                assert s.time_base is not None and s.duration is not None
                duration = float(s.duration * s.time_base)
                avg_fps = float(s.average_rate)
                times = np.array([float(f.time) for f in c.decode(s) if f.time is not None])
            rows.sort(key=lambda r: r[f"videos/{key}/from_timestamp"])
            t0 = np.array([r[f"videos/{key}/from_timestamp"] for r in rows])
            t1 = np.array([r[f"videos/{key}/to_timestamp"] for r in rows])
            lengths = np.array([r["length"] for r in rows])
            back_to_back = abs(t0[0]) < 1e-9 and np.allclose(t0[1:], t1[:-1], atol=1e-9)
            assert back_to_back, f"{path}: episodes not back to back from 0 s: {t0}, {t1}"
            np.testing.assert_allclose(t1 - t0, lengths / ex.fps, atol=1e-9,
                                       err_msg=f"{path}: to - from != length / fps")
            assert len(times) == lengths.sum(), f"{path}: {len(times)} frames, episodes of {lengths.sum()}"
            assert abs(duration - t1[-1]) < TOLERANCE_S, f"{path}: lasts {duration} s, episodes {t1[-1]} s"
            for r, start, offset in zip(rows, t0, np.r_[0, np.cumsum(lengths)[:-1]], strict=True):
                q = start + ts[r["dataset_from_index"]:r["dataset_to_index"]]
                k = np.rint(q * avg_fps).astype(int)  # decode_video_frames_torchcodec
                np.testing.assert_array_equal(k, offset + np.arange(r["length"]),
                                              err_msg=f"{path}: episode {r['episode_index']} frame indices")
                err = np.abs(times[k] - q).max()
                assert err < TOLERANCE_S, f"{path}: episode {r['episode_index']} frames {err:.2e} s off"


CHECKS = (check_info, check_files, check_data, check_tasks, check_episodes, check_stats, check_episode_stats,
          check_videos)


# --- the exports ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def pipeline_export(single_tables: tuple[pa.Table, pa.Table, pa.Table],
                    tmp_path_factory: pytest.TempPathFactory) -> Export:
    out = tmp_path_factory.mktemp("lerobot_schema") / "dataset"
    cfg = DatasetConfig(task="arrange the cup", image_width=64, image_height=48, export_zarr=False)
    info = build_dataset(*single_tables, out, cfg)
    return load_export(info.paths["lerobot"])


@pytest.fixture(scope="module")
def rollover_export(tmp_path_factory: pytest.TempPathFactory) -> Export:
    """Two robots, 32x32 noise video and 1 MB files, one file per chunk: the data roll into chunk-001 at
    the third episode, each camera's video at the second and the third (about 0.7 kB per noise frame)."""
    root = tmp_path_factory.mktemp("lerobot_rollover") / "lerobot"
    rng = np.random.default_rng(0)
    w = LeRobotWriter(root, 10, 2, (32, 32), "pick the noise", chunks_size=1, data_files_size_in_mb=1,
                      video_files_size_in_mb=1)
    for n in (4000, 4000, 3):
        w.begin_episode()
        ist = {}
        for cam in (0, 1):
            frames = rng.integers(0, 256, (n, 32, 32, 3), dtype=np.uint8)  # (n, H, W, 3)
            w.add_frames(cam, frames)
            ist[cam] = ImageStats()
            ist[cam].update(frames)
        state = rng.normal(size=(n, 14)).astype(np.float32)  # (n, 7 * robots)
        w.end_episode(state, np.concatenate([state[1:], state[-1:]]), ist)
    w.close()
    ex = load_export(root)
    assert ex.column("data/chunk_index").tolist() == [0, 0, 1]
    for cam in (0, 1):
        assert ex.column(f"videos/observation.images.camera{cam}/chunk_index").tolist() == [0, 1, 2]
    return ex


@pytest.fixture(params=[pytest.param("pipeline", marks=pytest.mark.render), "rollover"])
def export(request: pytest.FixtureRequest) -> Export:
    ex: Export = request.getfixturevalue(f"{request.param}_export")
    return ex


@pytest.mark.parametrize("check", CHECKS, ids=lambda c: c.__name__)
def test_export_matches_lerobot_schema(export: Export, check: Any) -> None:
    check(export)


def test_the_checks_catch_a_broken_export(rollover_export: Export) -> None:
    ex = rollover_export
    bare_tasks = pa.table({"task": ex.tasks["task"], "task_index": ex.tasks["task_index"]})  # no pandas index
    with pytest.raises(AssertionError, match="pandas metadata"):
        check_tasks(replace(ex, tasks=bare_tasks))
    stats = copy.deepcopy(ex.stats)
    del stats["action"]["q99"]
    with pytest.raises(AssertionError, match="q99"):
        check_stats(replace(ex, stats=stats))
    stats = copy.deepcopy(ex.stats)
    stats["observation.state"]["q50"] = np.asarray(stats["observation.state"]["mean"]).tolist()
    with pytest.raises(AssertionError, match="q50"):
        check_stats(replace(ex, stats=stats))
    info = copy.deepcopy(ex.info)
    info["data_path"] = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"  # v2.1's
    with pytest.raises(AssertionError):
        check_info(replace(ex, info=info))
    info = copy.deepcopy(ex.info)
    info["features"]["action"]["shape"] = [7]
    with pytest.raises(AssertionError, match="action"):
        check_data(replace(ex, info=info))
    key = "videos/observation.images.camera1/from_timestamp"
    shifted = ex.episodes.set_column(ex.episodes.schema.get_field_index(key), key,
                                     pc.add(ex.episodes[key], 0.5 / ex.fps))
    with pytest.raises(AssertionError, match="back to back"):
        check_videos(replace(ex, episodes=shifted))
    fewer = ex.data.drop_columns(["task_index"])
    with pytest.raises(AssertionError, match="columns"):
        check_data(replace(ex, data=fewer, schemas={k: (s.remove(s.get_field_index("task_index"))
                                                         if k.startswith("data/") else s)
                                                     for k, s in ex.schemas.items()}))
