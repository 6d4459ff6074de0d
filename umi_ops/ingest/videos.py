"""The content side of the ``video_timestamps`` stage: per video its camera, timing, frames and
IMU, its role and gripper, and how bad input shows up (docs/DESIGN.md sections 3 to 5).

:func:`ingest_scene` turns a scene's file registry (:func:`umi_ops.ingest.registry.scan_raw_videos`)
into three tables, each with its schema defined once here:

- ``videos`` (:data:`VIDEOS_SCHEMA`): exactly one row per registry row, sorted by ``file_name``.
  ``status`` is ``ok``; ``error`` (the file cannot be used; ``error`` names the file and the
  reason); ``duplicate`` (byte-identical to another file, the original, which ``error`` names: the one
  with a name as the camera writes it, GH010001.MP4 or GX.., GOPR.., GP.., before any other, then the
  first by name) or
  ``rejected`` (a usable video that the pipeline must not use, e.g. an unpaired demo in a
  two-camera scene; ``error`` says why) or ``chapter`` (a later chapter file of a recording the
  camera split, GH02xxxx..: the first chapter's row is the whole recording, ``chapters`` lists
  its files; see :func:`chapter_of`). Role, gripper and pairing: :mod:`umi_ops.ingest.roles`.
  ``work_path`` is the file later stages decode: the working-resolution proxy written while
  the recording is decoded here (:mod:`umi_ops.ingest.proxy`), or the recording itself; it holds
  every ``work_step``-th frame of the recording (2 for a 59.94 fps recording's proxy: frame ``k`` of
  the file is the recording's frame ``2k``).
- ``frames`` (:data:`FRAMES_SCHEMA`): one row per video frame of the ``ok`` and ``rejected``
  videos, sorted by ``video_id, frame_idx``. ``t_ns`` is ``start_t_ns`` plus the frame's
  sample time of the video track's ``stts`` table, so variable frame timing is kept as
  recorded (decode times, which equal presentation times for the constant-shift frame
  reordering that GoPro cameras and x264 write).
- ``imu`` (:data:`umi_ops.gopro.reader.IMU_SCHEMA`): the reader's IMU samples of the same
  videos, camera frame, sorted by ``video_id, t_ns``.

Times are int64 ns on the camera clock; ``start_t_ns`` is the first frame, ``end_t_ns`` the end
of the last frame. ``video_id`` is ``f"{scene}/{file stem}"`` (``f"{scene}/{file name}"`` for
files whose stems collide, e.g. ``A.MP4`` and ``A.MOV``).

Checks, each giving its row a status and a reason while the rest of the scene goes on: a
registry error, a zero-byte file, anything :func:`~umi_ops.gopro.reader.read_gopro` refuses
(not an MP4, truncated, no GPMF telemetry as in a phone video), no video track, no start time,
no IMU, undecodable video data; a file whose sha256 equals the original's (``duplicate``); a
start more than a day from the scene's median start; one camera serial whose recordings
overlap in time by more than a second, which one camera cannot do (two cameras reporting the
same serial: every overlapping recording gets ``error``).

Video frames are decoded one at a time and dropped (see :func:`umi_ops.ingest.roles.content_features`),
so memory does not grow with the length of a video. The same input gives identical tables.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import re
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc

from umi_ops.config import TagConfig
from umi_ops.gopro.mp4 import Mp4Error, read_movie
from umi_ops.gopro.reader import IMU_SCHEMA, GoProError, GoProFile, imu_table, read_gopro
from umi_ops.ingest.proxy import WORK_WIDTH, ProxyWriter, needs_proxy, proxy_step, work_size
from umi_ops.ingest.roles import (
    DEFAULT_TAGS,
    ContentFeatures,
    TagSampler,
    VideoFacts,
    assign_roles,
    content_features,
    load_manifest,
)

__all__ = [
    "FRAMES_SCHEMA",
    "IMU_SCHEMA",
    "MAX_START_OFFSET_NS",
    "SERIAL_OVERLAP_TOLERANCE_NS",
    "STATUSES",
    "VIDEOS_SCHEMA",
    "IngestResult",
    "ingest_scene",
    "video_ids",
]

NS_PER_S = 1_000_000_000
STATUSES = ("ok", "error", "duplicate", "rejected", "chapter")
#: A start further than this from the scene's median start is a camera clock that was not set.
MAX_START_OFFSET_NS = 86_400 * NS_PER_S
#: Recordings of one serial may touch (chapters), but not overlap by more than this.
SERIAL_OVERLAP_TOLERANCE_NS = NS_PER_S
#: A chapter file starts this close to its previous chapter's end, or it is not the same recording.
CHAPTER_GAP_TOLERANCE_NS = NS_PER_S

#: The ``videos`` table (docs/DESIGN.md section 5), one row per raw video file.
VIDEOS_SCHEMA = pa.schema(
    [
        pa.field("scene", pa.string(), nullable=False),
        pa.field("video_id", pa.string(), nullable=False),
        pa.field("file_name", pa.string(), nullable=False),
        pa.field("path", pa.string()),
        pa.field("sha256", pa.string()),
        pa.field("size_bytes", pa.int64()),
        pa.field("camera_serial", pa.string()),
        pa.field("camera_model", pa.string()),
        pa.field("firmware", pa.string()),
        pa.field("fps", pa.float64()),
        pa.field("fps_num", pa.int32()),
        pa.field("fps_den", pa.int32()),
        pa.field("n_frames", pa.int64()),
        pa.field("width", pa.int32()),
        pa.field("height", pa.int32()),
        pa.field("start_t_ns", pa.int64()),  # first frame, camera clock, ns since the Unix epoch
        pa.field("end_t_ns", pa.int64()),  # end of the last frame
        pa.field("duration_s", pa.float64()),
        pa.field("n_imu", pa.int64()),
        pa.field("imu_rate_hz", pa.float64()),
        pa.field("role", pa.string()),  # mapping | gripper_calibration | demo (null unless ok/rejected)
        pa.field("role_reason", pa.string()),
        pa.field("gripper_id", pa.int32()),
        pa.field("finger_tag_ids", pa.string()),  # "0,1"
        pa.field("pair_id", pa.string()),  # f"{scene}/pair{k:03d}", null when single
        pa.field("gripper_side", pa.string()),  # left | right in a pair
        pa.field("status", pa.string(), nullable=False),  # one of STATUSES
        pa.field("error", pa.string()),  # names the file and the reason; null when ok
        pa.field("warnings", pa.string()),  # the reader's warnings, "; "-joined
        pa.field("table_tag_fraction", pa.float64()),  # of the sampled frames
        pa.field("finger_cycles", pa.int32()),  # open/close cycles of the finger tags
        pa.field("gyro_mean_rad_s", pa.float64()),  # mean |ω|
        pa.field("chapters", pa.string()),  # the recording's chapter files in order, ","-joined; null: one file
        pa.field("work_path", pa.string()),  # what later stages decode: a working-resolution proxy, or ``path``
        pa.field("work_width", pa.int32()),
        pa.field("work_height", pa.int32()),
        pa.field("work_step", pa.int32()),  # work_path holds every work_step-th frame of the recording
        pa.field("readout_ms", pa.float64()),  # rolling-shutter readout (telemetry SROT); null: not recorded
    ]
)

#: The ``frames`` table: per video frame its time on the camera clock.
FRAMES_SCHEMA = pa.schema(
    [
        pa.field("video_id", pa.string(), nullable=False),
        pa.field("frame_idx", pa.int32(), nullable=False),
        pa.field("t_ns", pa.int64(), nullable=False),
    ]
)


@dataclass(frozen=True)
class IngestResult:
    """The three tables of one scene (schemas: VIDEOS_SCHEMA, FRAMES_SCHEMA, IMU_SCHEMA)."""

    videos: pa.Table
    frames: pa.Table
    imu: pa.Table


@dataclass
class _Video:
    """Work state of one registry row."""

    row: dict[str, Any]
    frame_t_ns: npt.NDArray[np.int64] | None = None
    imu: pa.Table | None = None
    gopro: GoProFile | None = None
    features: ContentFeatures | None = None
    paths: list[Path] | None = None  # the chapter files of a recording split in several, in order
    ticks: tuple[npt.NDArray[np.int64], int, int] | None = None  # video sample times, end, timescale (stts)

    @property
    def ok(self) -> bool:
        return bool(self.row["status"] == "ok")

    def fail(self, message: str, status: str = "error") -> None:
        self.row["status"] = status
        self.row["error"] = message
        self.frame_t_ns = None
        self.imu = None


def video_ids(scene: str, file_names: list[str]) -> dict[str, str]:
    """``{file_name: video_id}``: ``scene/stem``, or ``scene/file_name`` where stems collide."""
    stems = Counter(Path(n).stem for n in file_names)
    return {n: f"{scene}/{Path(n).stem if stems[Path(n).stem] == 1 else n}" for n in file_names}


def _iso(t_ns: int) -> str:
    return _dt.datetime.fromtimestamp(t_ns / NS_PER_S, tz=_dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def _read_facts(v: _Video, path: Path) -> None:
    """Camera, video, timing and IMU facts from the file's boxes and telemetry (no decoding)."""
    row = v.row
    gf = read_gopro(path)
    v.gopro = gf
    row.update(
        camera_serial=gf.serial,
        camera_model=gf.model,
        firmware=gf.firmware,
        warnings="; ".join(gf.warnings) or None,
    )
    if gf.video is None or gf.video.n_frames == 0:
        raise GoProError(f"{path}: no video track (telemetry only)")
    fps = gf.video.fps
    row.update(
        fps=float(fps) if fps else None,
        fps_num=fps.numerator if fps else None,
        fps_den=fps.denominator if fps else None,
        n_frames=gf.video.n_frames,
        width=gf.video.width,
        height=gf.video.height,
    )
    if gf.start_t_ns is None:
        raise GoProError(f"{path}: start time unknown (the MP4 has no creation time), frames cannot be timed")
    try:
        movie = read_movie(path)
    except Mp4Error as e:
        raise GoProError(f"{path}: {e}") from e
    track = next(t for t in movie.tracks if t.handler_type == "vide" and len(t.samples))
    if track.timescale <= 0:
        raise GoProError(f"{path}: video track has no timescale")
    ticks = track.samples.times.astype(np.int64)
    if np.any(np.diff(ticks) < 0):
        raise GoProError(f"{path}: video sample times (stts) go backwards")
    start = int(gf.start_t_ns)
    v.frame_t_ns = start + ticks * NS_PER_S // track.timescale
    end_ticks = int(ticks[-1] + track.samples.durations[-1])
    v.ticks = (ticks, end_ticks, int(track.timescale))
    end = start + end_ticks * NS_PER_S // track.timescale
    v.imu = imu_table(gf, row["video_id"])
    row.update(
        start_t_ns=start,
        end_t_ns=end,
        duration_s=(end - start) / NS_PER_S,
        n_imu=v.imu.num_rows,
        imu_rate_hz=gf.gyro.rate_hz if gf.gyro is not None else None,
        readout_ms=gf.readout_s * 1e3 if gf.readout_s is not None else None,
    )


#: GoPro chapter file names: ``GH``/``GX`` (H.264/HEVC) + chapter (01..) + recording number, and the
#: HERO5-era ``GOPRnnnn`` (chapter 1) and ``GPccnnnn`` (chapter cc + 1).
_CHAPTER = re.compile(r"^(?:(G[HX])(\d{2})(\d{4})|GOPR(\d{4})|GP(\d{2})(\d{4}))\.MP4$", re.IGNORECASE)


def chapter_of(file_name: str) -> tuple[str, str, int] | None:
    """``(family, recording number, chapter)`` of a GoPro chapter file name (chapter 1 first), else None."""
    m = _CHAPTER.match(file_name)
    if m is None:
        return None
    if m.group(1):
        return m.group(1).upper(), m.group(3), int(m.group(2))
    if m.group(4):
        return "GOPR", m.group(4), 1
    return "GOPR", m.group(6), int(m.group(5)) + 1


def chapter_name(family: str, number: str, chapter: int) -> str:
    """The file name a camera gives ``chapter`` of recording ``number`` (inverse of :func:`chapter_of`)."""
    if family == "GOPR":
        return f"GOPR{number}.MP4" if chapter == 1 else f"GP{chapter - 1:02d}{number}.MP4"
    return f"{family}{chapter:02d}{number}.MP4"


def _join_chapters(videos: list[_Video]) -> None:
    """Read each recording split into chapter files as one video (its first chapter's row).

    The later chapters' rows get status ``chapter`` (``error`` names the recording they belong to). A
    chapter missing before the last one found, or one that cannot be read, fails every chapter of the
    recording with an error naming it. Chapters of one recording share the camera serial."""
    groups: dict[tuple[str, str, str | None], list[tuple[int, _Video]]] = {}
    broken: dict[tuple[str, str], list[tuple[int, _Video]]] = {}
    for v in videos:
        c = chapter_of(str(v.row["file_name"]))
        if c is None or v.row["status"] == "duplicate":
            continue
        fam, num, k = c
        if v.ok:
            groups.setdefault((fam, num, v.row["camera_serial"]), []).append((k, v))
        else:
            broken.setdefault((fam, num), []).append((k, v))
    for (fam, num, _serial), members in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1], str(kv[0][2]))):
        bad = broken.get((fam, num), [])
        if len(members) == 1 and members[0][0] == 1 and not bad:
            continue
        members.sort(key=lambda kv: kv[0])
        have = {k for k, _ in members}
        names = [str(v.row["file_name"]) for _, v in members]
        last = max(have | {k for k, _ in bad})
        missing = [k for k in range(1, last + 1) if k not in have]
        if missing:
            unreadable = {k: v for k, v in bad if k in missing}
            what = "; ".join(
                f"chapter {chapter_name(fam, num, k)} " + (f"cannot be read ({unreadable[k].row['error']})"
                                                           if k in unreadable else "is missing")
                for k in missing)
            for _, v in members:
                v.fail(f"{v.row['path']}: recording {fam}..{num} is split into chapters and {what} (the folder "
                       f"has {', '.join(names)}): copy every chapter of the recording into raw_videos/")
            continue
        first = members[0][1]
        _merge(first, [v for _, v in members])


def _merge(first: _Video, chapters: list[_Video]) -> None:
    """Make ``first`` the whole recording of ``chapters`` (in order); the others become ``chapter`` rows."""
    row = first.row
    keys = ("fps_num", "fps_den", "width", "height")
    for v in chapters[1:]:
        if any(v.row[k] != row[k] for k in keys):
            got = ", ".join(f"{k} {v.row[k]} vs {row[k]}" for k in keys if v.row[k] != row[k])
            for c in chapters:
                c.fail(f"{c.row['path']}: the chapters of {row['file_name']} were recorded in different modes "
                       f"({v.row['file_name']}: {got})")
            return
    # A chapter continues where the one before it ended: its own start time (a timecode) is exact to a frame
    # only, so its frames and IMU samples are moved onto the end of the previous chapter.
    names = [str(c.row["file_name"]) for c in chapters]
    times: list[npt.NDArray[np.int64]] = []
    imus: list[pa.Table] = []
    start = int(row["start_t_ns"])
    assert first.ticks is not None
    scale = first.ticks[2]
    off = 0  # ticks of the chapters before this one (one time base: no rounding builds up)
    for c in chapters:
        assert c.frame_t_ns is not None and c.imu is not None and c.ticks is not None
        ticks, n_ticks, ts = c.ticks
        if ts != scale:
            for x in chapters:
                x.fail(f"{x.row['path']}: the chapters of {row['file_name']} have different video time scales "
                       f"({c.row['file_name']}: {ts} vs {scale})")
            return
        begin = start + off * NS_PER_S // scale
        shift = begin - int(c.row["start_t_ns"])
        if abs(shift) > CHAPTER_GAP_TOLERANCE_NS:
            for x in chapters:
                x.fail(f"{x.row['path']}: chapter {c.row['file_name']} of {row['file_name']} starts "
                       f"{-shift / NS_PER_S:+.3f} s after the previous chapter's end: not one recording")
            return
        times.append(start + (ticks + off) * NS_PER_S // scale)
        t = pc.add(c.imu.column("t_ns"), pa.scalar(shift, pa.int64()))
        imus.append(c.imu.set_column(c.imu.schema.get_field_index("t_ns"), "t_ns", t))
        off += n_ticks
    end = start + off * NS_PER_S // scale
    t_all = np.concatenate(times)
    imu = pa.concat_tables(imus)
    imu = imu.set_column(0, "video_id", pa.array([row["video_id"]] * imu.num_rows, pa.string()))
    row.update(
        n_frames=len(t_all),
        end_t_ns=end,
        duration_s=(end - int(row["start_t_ns"])) / NS_PER_S,
        n_imu=imu.num_rows,
        size_bytes=sum(int(c.row["size_bytes"] or 0) for c in chapters),
        chapters=",".join(names),
    )
    first.frame_t_ns, first.imu = t_all, imu
    first.paths = [Path(c.row["path"]) for c in chapters]
    for k, c in enumerate(chapters[1:], start=2):
        c.fail(f"{c.row['path']}: chapter {k} of the recording {row['file_name']}, read as part of it",
               status="chapter")


def _check_start_times(videos: list[_Video]) -> None:
    """Flag videos whose clock is more than a day away from the scene's majority.

    The reference is the largest group of starts that fit in one day; it must hold more than
    half of the readable videos. Without such a majority (e.g. sample files from different
    years) no clock is singled out: every video gets a warning instead.
    """
    ok = [v for v in videos if v.ok]
    if not ok:
        return
    starts = sorted(int(v.row["start_t_ns"]) for v in ok)
    best_lo, best_n = 0, 0
    for i, s0 in enumerate(starts):
        n = int(np.searchsorted(starts, s0 + MAX_START_OFFSET_NS, side="right")) - i
        if n > best_n:
            best_lo, best_n = i, n
    if 2 * best_n <= len(starts):
        for v in ok:
            note = "start times of this scene span more than a day with no majority; clocks not compared"
            v.row["warnings"] = f"{v.row['warnings']}; {note}" if v.row["warnings"] else note
        return
    median = int(np.median(starts[best_lo : best_lo + best_n]))
    for v in ok:
        off = int(v.row["start_t_ns"]) - median
        if abs(off) > MAX_START_OFFSET_NS:
            v.fail(
                f"{v.row['path']}: start time {_iso(v.row['start_t_ns'])} is {off / MAX_START_OFFSET_NS:+.2f} "
                f"days from the scene's median start {_iso(median)} (camera clock not set, or a file of "
                "another session)"
            )


def _check_serial_overlaps(videos: list[_Video]) -> None:
    by_serial: dict[str, list[_Video]] = {}
    for v in videos:
        if v.ok and v.row["camera_serial"]:
            by_serial.setdefault(v.row["camera_serial"], []).append(v)
    for serial, vs in sorted(by_serial.items()):
        clash: dict[str, list[str]] = {}
        for i, a in enumerate(vs):
            for b in vs[i + 1:]:
                ov = min(a.row["end_t_ns"], b.row["end_t_ns"]) - max(a.row["start_t_ns"], b.row["start_t_ns"])
                if ov > SERIAL_OVERLAP_TOLERANCE_NS:
                    clash.setdefault(a.row["file_name"], []).append(f"{b.row['file_name']} ({ov / NS_PER_S:.1f} s)")
                    clash.setdefault(b.row["file_name"], []).append(f"{a.row['file_name']} ({ov / NS_PER_S:.1f} s)")
        for v in vs:
            others = clash.get(v.row["file_name"])
            if others:
                v.fail(
                    f"{v.row['path']}: camera serial {serial} also records {', '.join(others)} at the same "
                    "time, which one camera cannot do: two cameras report the same serial (or one "
                    "recording is in the scene twice, re-encoded)"
                )


def _decode_features(v: _Video, path: Path, sampler: TagSampler, tags: TagConfig, proxy_dir: Path | None,
                     work_width: int) -> None:
    """Decode the recording once: its tag features, and its proxy when it needs one (:mod:`umi_ops.ingest.proxy`)."""
    gf = v.gopro
    assert gf is not None
    row = v.row
    paths = v.paths or [path]
    w, h = int(row["width"]), int(row["height"])
    proxy = None
    if proxy_dir is not None and needs_proxy(w, h, len(paths), work_width):
        fps = Fraction(int(row["fps_num"]), int(row["fps_den"]))
        proxy = ProxyWriter(Path(proxy_dir) / f"{Path(str(row['file_name'])).stem}.mp4", *work_size(w, h, work_width),
                            fps, step=proxy_step(float(fps)))
    try:
        with proxy if proxy is not None else contextlib.nullcontext():
            v.features = content_features(
                paths,
                fps=float(row["fps"] or 0.0),
                n_frames=int(row["n_frames"]),
                gyro_xyz=gf.gyro.xyz if gf.gyro is not None else None,
                duration_s=float(row["duration_s"]),
                tags=tags,
                sampler=sampler,
                proxy=proxy,
            )
    except (av.error.FFmpegError, ValueError, IndexError) as e:
        v.fail(f"{path}: video data cannot be decoded ({type(e).__name__}: {e})")
        return
    if proxy is not None:
        row.update(work_path=str(proxy.path), work_width=proxy.width, work_height=proxy.height, work_step=proxy.step)
    else:
        row.update(work_path=row["path"], work_width=w, work_height=h, work_step=1)
    f = v.features
    if f.n_decoded == 0:
        v.fail(f"{path}: no video frame could be decoded")
        return
    if f.n_decoded < int(v.row["n_frames"]):
        note = f"decoded {f.n_decoded} of {v.row['n_frames']} frames"
        v.row["warnings"] = f"{v.row['warnings']}; {note}" if v.row["warnings"] else note
    v.row.update(
        table_tag_fraction=f.table_fraction,
        finger_cycles=f.cycles,
        gyro_mean_rad_s=f.gyro_mean_rad_s,
    )
    v.gopro = None  # the IMU arrays live on in v.imu; the rest is not needed


_CAMERA_NAME = re.compile(r"^(G[HXLP]\d{6}|GOPR\d{4}|GP\d{6})\.MP4$", re.IGNORECASE)


def _originals(rows: Sequence[Mapping[str, Any]]) -> dict[str, str]:
    """sha256 -> the file name kept as the original among byte-identical files: a camera's own name
    (GH010001.MP4, GX.., GOPR.., GP..) before a copy's (COPY_OF_DEMO.MP4), then the first by name."""
    out: dict[str, str] = {}
    for r in rows:
        sha, name = r.get("sha256"), str(r["file_name"])
        if not sha or r.get("error") or r.get("size_bytes") == 0:
            continue
        key = (not _CAMERA_NAME.match(name), name)
        if sha not in out or key < (not _CAMERA_NAME.match(out[sha]), out[sha]):
            out[str(sha)] = name
    return out


def ingest_scene(
    scene_dir: Path,
    registry: pa.Table,
    *,
    tags: TagConfig = DEFAULT_TAGS,
    manifest: Mapping[str, Any] | None = None,
    progress: Callable[[int, int], None] | None = None,
    proxy_dir: Path | None = None,
    work_width: int = WORK_WIDTH,
) -> IngestResult:
    """The ``videos``, ``frames`` and ``imu`` tables of one scene (see the module docstring).

    ``registry``: rows of :data:`~umi_ops.ingest.registry.RAW_VIDEOS_SCHEMA`. ``manifest``: a
    manifest dict (:func:`~umi_ops.ingest.roles.load_manifest` format); None reads
    ``scene_dir/manifest.yaml`` when it exists (an invalid one raises
    :class:`~umi_ops.ingest.roles.ManifestError`: roles must not silently ignore it).
    ``progress(done, total)`` is called as each file is finished. ``proxy_dir``: where the
    working-resolution proxies go (:mod:`umi_ops.ingest.proxy`; None: no proxies, every stage
    decodes the recordings themselves, and a recording in chapters is an error). Never raises for
    a bad video: every registry row gets exactly one ``videos`` row."""
    scene_dir = Path(scene_dir)
    scene = scene_dir.name
    if manifest is None:
        manifest = load_manifest(scene_dir)
    rows = sorted(registry.to_pylist(), key=lambda r: str(r["file_name"]))
    ids = video_ids(scene, [str(r["file_name"]) for r in rows])
    total = len(rows)
    done = 0

    def tick() -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done, total)

    videos: list[_Video] = []
    ticked: set[int] = set()
    original_of = _originals(rows)
    for r in rows:
        name = str(r["file_name"])
        row: dict[str, Any] = {f.name: None for f in VIDEOS_SCHEMA}
        path = Path(r["path"]) if r.get("path") else scene_dir / "raw_videos" / name
        row.update(
            scene=scene, video_id=ids[name], file_name=name, path=str(path), sha256=r.get("sha256"),
            size_bytes=r.get("size_bytes"), status="ok",
        )
        v = _Video(row)
        videos.append(v)
        sha = r.get("sha256")
        if r.get("error"):
            v.fail(str(r["error"]))
        elif r.get("size_bytes") == 0:
            v.fail(f"{path}: empty file (0 bytes)")
        elif sha and original_of.get(sha, name) != name:
            v.fail(f"{path}: same content as {original_of[sha]} (sha256 {sha[:16]}...)", status="duplicate")
        else:
            try:
                _read_facts(v, path)
            except GoProError as e:
                v.fail(str(e))
            except (OSError, ValueError, IndexError, KeyError) as e:  # damaged files the reader did not foresee
                v.fail(f"{path}: unreadable ({type(e).__name__}: {e})")
        if not v.ok:
            ticked.add(id(v))
            tick()

    _join_chapters(videos)
    if proxy_dir is None:
        for v in videos:
            if v.ok and v.paths:
                v.fail(f"{v.row['path']}: a recording in chapters ({v.row['chapters']}) is read through a proxy, "
                       "and this ingest writes none (no proxy_dir)")
    for v in videos:
        if not v.ok and id(v) not in ticked:
            tick()
    _check_start_times(videos)
    _check_serial_overlaps(videos)

    sampler = TagSampler(tags)
    for v in videos:
        if v.ok:
            _decode_features(v, Path(v.row["path"]), sampler, tags, proxy_dir, work_width)
            tick()
        v.gopro = None

    ok = [v for v in videos if v.ok]
    facts = []
    for v in ok:
        assert v.features is not None
        facts.append(VideoFacts(v.row["file_name"], v.row["camera_serial"], v.row["start_t_ns"],
                                v.row["end_t_ns"], v.features))
    for v, d in zip(ok, assign_roles(scene, facts, tags=tags, manifest=manifest), strict=True):
        v.row.update(
            role=d.role, role_reason=d.role_reason, gripper_id=d.gripper_id, finger_tag_ids=d.finger_tag_ids,
            pair_id=d.pair_id, gripper_side=d.gripper_side, status=d.status, error=d.error,
        )
    return IngestResult(
        videos=pa.Table.from_pylist([v.row for v in videos], schema=VIDEOS_SCHEMA),
        frames=_frames_table(videos),
        imu=_imu_table(videos),
    )


def _kept(videos: list[_Video]) -> list[_Video]:
    return sorted((v for v in videos if v.row["status"] in ("ok", "rejected")), key=lambda v: v.row["video_id"])


def _frames_table(videos: list[_Video]) -> pa.Table:
    parts = []
    for v in _kept(videos):
        t = v.frame_t_ns
        assert t is not None
        parts.append(
            pa.table(
                {
                    "video_id": pa.array([v.row["video_id"]] * len(t), pa.string()),
                    "frame_idx": pa.array(np.arange(len(t), dtype=np.int32)),
                    "t_ns": pa.array(t, pa.int64()),
                },
                schema=FRAMES_SCHEMA,
            )
        )
    return pa.concat_tables(parts) if parts else FRAMES_SCHEMA.empty_table()


def _imu_table(videos: list[_Video]) -> pa.Table:
    parts = [v.imu for v in _kept(videos) if v.imu is not None]
    if not parts:
        return IMU_SCHEMA.empty_table()
    return pa.concat_tables(parts).sort_by([("video_id", "ascending"), ("t_ns", "ascending")])
