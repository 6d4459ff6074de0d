"""LeRobot dataset v3.0, written directly (lerobot itself cannot be installed here), and its reader.

Layout (LeRobot's ``codebase_version`` "v3.0"; paths from ``meta/info.json``)::

    lerobot/
      meta/info.json                 fps, features, totals, chunks_size, path templates
      meta/stats.json                per feature: min, max, mean, std, count (images (3, 1, 1) in [0, 1])
      meta/tasks.parquet             task (pandas index) -> task_index
      meta/episodes/chunk-000/file-000.parquet   one row per episode: length, tasks, indices,
                                     data/ and videos/<key>/ chunk and file, from/to timestamps, stats/...
      data/chunk-XXX/file-YYY.parquet            one row per frame
      videos/observation.images.camera{i}/chunk-XXX/file-YYY.mp4  episodes back to back

Frame rows: ``observation.state`` and ``action`` (float32, 7 per robot: eef position x, y, z
(world, m), rotation vector x, y, z, gripper width (m)), ``timestamp`` (frame_index / fps, s),
``frame_index`` (within the episode), ``episode_index``, ``index`` (global), ``task_index``.
``action`` is the next step's state (UMI's absolute target; the last step repeats its own
state); relative actions are the policy's business. Episodes are appended to the current
data and video files until those pass ``data_files_size_in_mb`` / ``video_files_size_in_mb``,
then the next file starts (``chunks_size`` files per chunk folder), as LeRobot does.
Video frame ``k`` of an episode sits at ``from_timestamp + k / fps`` in its file.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from numpy.typing import NDArray

from umi_ops.datasets.stats import ImageStats, RunningStats

__all__ = [
    "CODEBASE_VERSION",
    "LeRobotData",
    "LeRobotWriter",
    "image_key",
    "read_lerobot",
    "state_names",
]

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
_ENCODERS = {"h264": "libx264", "hevc": "libx265", "libsvtav1": "libsvtav1"}
_CODEC_NAMES = {"h264": "h264", "hevc": "hevc", "libsvtav1": "av1"}
_INDEX_FEATURES = ("frame_index", "episode_index", "index", "task_index")
_MB = 1024 * 1024


def image_key(camera: int) -> str:
    return f"observation.images.camera{camera}"


def state_names(n_robots: int) -> list[str]:
    """Names of the ``observation.state`` / ``action`` components, robot 0 first."""
    names: list[str] = []
    for i in range(n_robots):
        names += [f"robot{i}_eef_pos_{a}" for a in "xyz"]
        names += [f"robot{i}_eef_rot_axis_angle_{a}" for a in "xyz"]
        names.append(f"robot{i}_gripper_width")
    return names


def _next_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    return (chunk + 1, 0) if file == chunks_size - 1 else (chunk, file + 1)


@dataclass(frozen=True)
class VideoSettings:
    codec: str = "h264"  # h264 | hevc | libsvtav1
    crf: int = 23
    gop: int = 2
    preset: str = "fast"


class _VideoFiles:
    """One camera's MP4 files: frames appended with pts = their index in the file (time base 1/fps)."""

    def __init__(self, root: Path, key: str, fps: int, hw: tuple[int, int], settings: VideoSettings,
                 chunks_size: int, max_mb: int) -> None:
        self.root, self.key, self.fps, self.hw = root, key, fps, hw
        self.settings, self.chunks_size, self.max_bytes = settings, chunks_size, max_mb * _MB
        self.chunk, self.file = 0, 0
        self.frames = 0  # in the current file
        self.bytes = 0
        self._container: Any = None
        self._stream: Any = None

    def _path(self) -> Path:
        return self.root / VIDEO_PATH.format(video_key=self.key, chunk_index=self.chunk, file_index=self.file)

    def _open(self) -> None:
        path = self._path()
        path.parent.mkdir(parents=True, exist_ok=True)
        s = self.settings
        options = {"crf": str(s.crf), "g": str(s.gop)}
        if s.codec in ("h264", "hevc"):
            options["preset"] = s.preset
        if s.codec == "hevc":
            options["x265-params"] = "log-level=error"
        self._container = av.open(str(path), mode="w")
        stream = self._container.add_stream(_ENCODERS[s.codec], rate=self.fps, options=options)
        stream.height, stream.width = self.hw
        stream.pix_fmt = "yuv420p"
        stream.codec_context.time_base = Fraction(1, self.fps)
        self._stream = stream
        self.frames = 0
        self.bytes = 0

    def start_episode(self) -> tuple[int, int, float]:
        """(chunk_index, file_index, from_timestamp) of the next episode, starting a new file when full."""
        if self._container is not None and self.bytes >= self.max_bytes:
            self.close()
            self.chunk, self.file = _next_file(self.chunk, self.file, self.chunks_size)
        if self._container is None:
            self._open()
        return self.chunk, self.file, self.frames / self.fps

    def write(self, frames: NDArray[np.uint8]) -> None:
        for img in frames:
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            vf.pts = self.frames
            vf.time_base = Fraction(1, self.fps)
            self._mux(self._stream.encode(vf))
            self.frames += 1

    def _mux(self, packets: list[Any]) -> None:
        for p in packets:
            self.bytes += p.size
            self._container.mux(p)

    def close(self) -> None:
        if self._container is None:
            return
        self._mux(self._stream.encode(None))
        self._container.close()
        self._container = None
        self._stream = None


class _ParquetFiles:
    """Rows appended to ``template`` files, a new file once one passes ``max_mb`` (at a write boundary)."""

    def __init__(self, root: Path, template: str, schema: pa.Schema, chunks_size: int, max_mb: int) -> None:
        self.root, self.template, self.schema = root, template, schema
        self.chunks_size, self.max_bytes = chunks_size, max_mb * _MB
        self.chunk, self.file = 0, 0
        self.bytes = 0
        self._writer: pq.ParquetWriter | None = None

    def write(self, table: pa.Table) -> tuple[int, int]:
        if self._writer is not None and self.bytes >= self.max_bytes:
            self.close()
            self.chunk, self.file = _next_file(self.chunk, self.file, self.chunks_size)
        if self._writer is None:
            path = self.root / self.template.format(chunk_index=self.chunk, file_index=self.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = pq.ParquetWriter(str(path), self.schema, compression="snappy")
            self.bytes = 0
        self._writer.write_table(table.cast(self.schema))
        self.bytes += table.nbytes
        return self.chunk, self.file

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
        self._writer = None


def _tasks_table(tasks: list[str]) -> pa.Table:
    """``meta/tasks.parquet`` as LeRobot (0.4 to 0.7) writes it from pandas: ``task_index`` with the task strings
    as the index, named ``task`` (``pd.Index(tasks, name="task")``)."""
    t = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
             "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    return t.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


class LeRobotWriter:
    """Streams episodes into a new LeRobot v3.0 dataset at ``root`` (which must not exist)."""

    def __init__(self, root: Path, fps: int, n_robots: int, image_hw: tuple[int, int], task: str, *,
                 robot_type: str | None = None, video: VideoSettings | None = None, chunks_size: int = 1000,
                 data_files_size_in_mb: int = 100, video_files_size_in_mb: int = 200) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=False)
        self.fps, self.n_robots, self.hw, self.task = fps, n_robots, image_hw, task
        self.robot_type = robot_type
        self.video = video or VideoSettings()
        self.chunks_size = chunks_size
        self.data_mb, self.video_mb = data_files_size_in_mb, video_files_size_in_mb
        self.dim = 7 * n_robots
        self.video_keys = [image_key(i) for i in range(n_robots)]
        self._videos = {k: _VideoFiles(self.root, k, fps, image_hw, self.video, chunks_size, video_files_size_in_mb)
                        for k in self.video_keys}
        vec = pa.list_(pa.float32(), self.dim)
        self._data = _ParquetFiles(self.root, DATA_PATH, pa.schema([
            ("observation.state", vec), ("action", vec), ("timestamp", pa.float32()),
            ("frame_index", pa.int64()), ("episode_index", pa.int64()), ("index", pa.int64()),
            ("task_index", pa.int64())]), chunks_size, data_files_size_in_mb)
        self._episodes: _ParquetFiles | None = None
        self._episode_rows: list[dict[str, Any]] = []
        self._stats: dict[str, RunningStats | ImageStats] = {}
        self.n_episodes = 0
        self.n_frames = 0
        self._current: dict[str, Any] | None = None

    # --- per episode -------------------------------------------------------------------------------------
    def begin_episode(self) -> None:
        if self._current is not None:
            raise RuntimeError("begin_episode called twice without end_episode")
        self._current = {"videos": {k: v.start_episode() for k, v in self._videos.items()}, "frames": {}}

    def add_frames(self, camera: int, frames: NDArray[np.uint8]) -> None:
        if self._current is None:
            raise RuntimeError("add_frames outside an episode")
        key = image_key(camera)
        self._videos[key].write(frames)
        self._current["frames"][key] = self._current["frames"].get(key, 0) + len(frames)

    def end_episode(self, state: NDArray[np.float32], action: NDArray[np.float32],
                    image_stats: dict[int, ImageStats], extra: dict[str, Any] | None = None) -> None:
        """Write the episode's frame rows (``state``, ``action``: (n, 7 * n_robots)) and its metadata row."""
        if self._current is None:
            raise RuntimeError("end_episode without begin_episode")
        n = len(state)
        if state.shape != (n, self.dim) or action.shape != (n, self.dim):
            raise ValueError(f"state/action must be ({n}, {self.dim}), got {state.shape}, {action.shape}")
        for key in self.video_keys:
            got = self._current["frames"].get(key, 0)
            if got != n:
                raise ValueError(f"{key}: {got} video frames for an episode of {n} steps")
        e, start = self.n_episodes, self.n_frames
        cols: dict[str, NDArray[Any]] = {
            "observation.state": np.asarray(state, np.float32), "action": np.asarray(action, np.float32),
            "timestamp": (np.arange(n) / self.fps).astype(np.float32),
            "frame_index": np.arange(n, dtype=np.int64), "episode_index": np.full(n, e, np.int64),
            "index": np.arange(start, start + n, dtype=np.int64), "task_index": np.zeros(n, np.int64),
        }
        schema = self._data.schema
        table = pa.Table.from_arrays(
            [pa.FixedSizeListArray.from_arrays(pa.array(v.ravel(), pa.float32()), self.dim) if v.ndim == 2
             else pa.array(v, schema.field(k).type) for k, v in cols.items()], schema=schema)
        chunk, file = self._data.write(table)
        ep_stats: dict[str, RunningStats | ImageStats] = {}
        for k, v in cols.items():
            rs = RunningStats((self.dim,) if v.ndim == 2 else (1,))
            rs.update(v.reshape(n, -1))
            ep_stats[k] = rs
        for cam, ist in image_stats.items():
            ep_stats[image_key(cam)] = ist
        row: dict[str, Any] = {"episode_index": e, "tasks": [self.task], "length": n,
                               "data/chunk_index": chunk, "data/file_index": file,
                               "dataset_from_index": start, "dataset_to_index": start + n}
        for key, (vc, vf, t0) in self._current["videos"].items():
            row[f"videos/{key}/chunk_index"] = vc
            row[f"videos/{key}/file_index"] = vf
            row[f"videos/{key}/from_timestamp"] = t0
            row[f"videos/{key}/to_timestamp"] = t0 + n / self.fps
        for key, st in ep_stats.items():
            for name, val in st.to_dict().items():
                row[f"stats/{key}/{name}"] = val
            if key in self._stats:
                self._stats[key].merge(st)  # type: ignore[arg-type]
            else:
                self._stats[key] = _copy_stats(st)
        row["meta/episodes/chunk_index"] = 0
        row["meta/episodes/file_index"] = 0
        row.update(extra or {})
        self._episode_rows.append(row)
        if len(self._episode_rows) >= 64:
            self._flush_episodes()
        self.n_episodes += 1
        self.n_frames += n
        self._current = None

    def _flush_episodes(self) -> None:
        if not self._episode_rows:
            return
        if self._episodes is None:
            schema = pa.Table.from_pylist(self._episode_rows).schema
            self._episodes = _ParquetFiles(self.root, EPISODES_PATH, schema, self.chunks_size, 1 << 20)
        self._episodes.write(pa.Table.from_pylist(self._episode_rows, schema=self._episodes.schema))
        self._episode_rows.clear()

    # --- finish ----------------------------------------------------------------------------------------------
    def features(self) -> dict[str, dict[str, Any]]:
        names = state_names(self.n_robots)
        feats: dict[str, dict[str, Any]] = {
            "observation.state": {"dtype": "float32", "shape": [self.dim], "names": names},
            "action": {"dtype": "float32", "shape": [self.dim], "names": names},
        }
        h, w = self.hw
        for key in self.video_keys:
            feats[key] = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                          "info": {"video.height": h, "video.width": w, "video.codec": _CODEC_NAMES[self.video.codec],
                                   "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": self.fps,
                                   "video.channels": 3, "has_audio": False}}
        feats["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
        for k in _INDEX_FEATURES:
            feats[k] = {"dtype": "int64", "shape": [1], "names": None}
        return feats

    def close(self) -> dict[str, Any]:
        """Finish the files and write ``meta/``; returns ``info``."""
        if self._current is not None:
            raise RuntimeError("close inside an episode")
        for v in self._videos.values():
            v.close()
        self._data.close()
        self._flush_episodes()
        if self._episodes is not None:
            self._episodes.close()
        meta = self.root / "meta"
        meta.mkdir(exist_ok=True)
        pq.write_table(_tasks_table([self.task]), str(meta / "tasks.parquet"))
        info = {
            "codebase_version": CODEBASE_VERSION, "robot_type": self.robot_type,
            "total_episodes": self.n_episodes, "total_frames": self.n_frames, "total_tasks": 1,
            "chunks_size": self.chunks_size, "data_files_size_in_mb": self.data_mb,
            "video_files_size_in_mb": self.video_mb, "fps": self.fps,
            "splits": {"train": f"0:{self.n_episodes}"}, "data_path": DATA_PATH, "video_path": VIDEO_PATH,
            "features": self.features(),
        }
        (meta / "info.json").write_text(json.dumps(info, indent=4))
        stats = {k: s.to_dict() for k, s in self._stats.items()}
        (meta / "stats.json").write_text(json.dumps(stats, indent=4))
        return info


def _copy_stats(s: RunningStats | ImageStats) -> RunningStats | ImageStats:
    if isinstance(s, ImageStats):
        ci = ImageStats(s.hist.shape[0])
        ci.merge(s)
        return ci
    cr = RunningStats(s.shape)
    cr.merge(s)
    return cr


@dataclass
class LeRobotData:
    """A LeRobot v3.0 dataset opened by :func:`read_lerobot`: metadata and the frame rows (low-dim only);
    video frames are decoded on request with :meth:`video_frame`."""

    root: Path
    info: dict[str, Any]
    stats: dict[str, Any]
    tasks: pa.Table
    episodes: pa.Table
    frames: pa.Table

    @property
    def fps(self) -> int:
        return int(self.info["fps"])

    @property
    def video_keys(self) -> list[str]:
        return [k for k, f in self.info["features"].items() if f["dtype"] == "video"]

    def episode(self, episode_index: int) -> dict[str, Any]:
        rows = self.episodes.filter(pc.equal(self.episodes["episode_index"], episode_index)).to_pylist()
        if not rows:
            raise IndexError(f"{self.root}: no episode {episode_index} (of {self.episodes.num_rows})")
        return rows[0]

    def video_path(self, episode_index: int, key: str) -> Path:
        ep = self.episode(episode_index)
        return self.root / self.info["video_path"].format(
            video_key=key, chunk_index=ep[f"videos/{key}/chunk_index"], file_index=ep[f"videos/{key}/file_index"])

    def video_frame(self, episode_index: int, frame_index: int, camera: int = 0) -> NDArray[np.uint8]:
        """Frame ``frame_index`` of episode ``episode_index``, camera ``camera``: (H, W, 3) uint8 RGB."""
        key = image_key(camera)
        ep = self.episode(episode_index)
        if not 0 <= frame_index < ep["length"]:
            raise IndexError(f"episode {episode_index} has {ep['length']} frames, asked for {frame_index}")
        ts = ep[f"videos/{key}/from_timestamp"] + frame_index / self.fps
        return decode_frame_at(self.video_path(episode_index, key), ts, tolerance_s=0.25 / self.fps)


def decode_frame_at(path: Path, ts: float, tolerance_s: float) -> NDArray[np.uint8]:
    """The frame of ``path`` presented at ``ts`` seconds (within ``tolerance_s``), RGB."""
    with av.open(str(path)) as c:
        stream = c.streams.video[0]
        tb = stream.time_base
        if tb is None:
            raise ValueError(f"{path}: the video stream has no time base")
        c.seek(max(0, int(ts / tb) - 1), stream=stream, backward=True, any_frame=False)
        for frame in c.decode(stream):
            if frame.pts is None:
                continue
            t = float(frame.pts * tb)
            if t >= ts - tolerance_s:
                if abs(t - ts) > tolerance_s:
                    break
                return np.asarray(frame.to_ndarray(format="rgb24"), dtype=np.uint8)
    raise ValueError(f"{path}: no frame at {ts:.4f} s (tolerance {tolerance_s:.4f} s)")


def read_lerobot(path: Path | str) -> LeRobotData:
    """Open a LeRobot v3.0 dataset folder (``meta/``, ``data/``, ``videos/``)."""
    root = Path(path)
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise FileNotFoundError(f"{info_path}: not a LeRobot dataset (no meta/info.json)")
    info = json.loads(info_path.read_text())
    if info.get("codebase_version") != CODEBASE_VERSION:
        raise ValueError(f"{info_path}: codebase_version {info.get('codebase_version')!r}, expected {CODEBASE_VERSION}")
    stats_path = root / "meta" / "stats.json"
    stats = json.loads(stats_path.read_text()) if stats_path.is_file() else {}
    ep_files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    data_files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    episodes = pa.concat_tables([pq.read_table(str(p)) for p in ep_files]) if ep_files else pa.table({})
    frames = pa.concat_tables([pq.read_table(str(p)) for p in data_files]) if data_files else pa.table({})
    return LeRobotData(root, info, stats, pq.read_table(str(root / "meta" / "tasks.parquet")), episodes, frames)
