"""A minimal ISO-BMFF (MP4/MOV) box walker for GoPro files.

Reads only what the GoPro reader needs, without loading ``mdat``: the movie header
(``mvhd``: creation time, 1904 epoch, 1-s resolution), every track's header, media header
(``mdhd``: timescale, duration), handler (``hdlr``), first sample entry (``stsd``) and sample
table (``stsz``, ``stco``/``co64``, ``stsc``, ``stts``), the ``tmcd`` timecode of the first
frame, and the child boxes of ``moov/udta`` (GoPro keeps its ``GPMF`` box with the camera
serial ``CASN`` and model ``MINF`` there).

Times in this module are integers in the track's media timescale (ticks); the reader turns
them into nanoseconds. All offsets are absolute byte offsets in the file.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import numpy as np
import numpy.typing as npt

__all__ = [
    "MP4_EPOCH_OFFSET_S",
    "Box",
    "Movie",
    "Mp4Error",
    "SampleTable",
    "TelemetryPayload",
    "Timecode",
    "Track",
    "iter_boxes",
    "read_movie",
    "read_sample",
    "read_timecode",
    "telemetry_payloads",
    "telemetry_track",
    "top_level_boxes",
]

#: Seconds from the MP4 epoch (1904-01-01 UTC) to the Unix epoch (1970-01-01 UTC).
MP4_EPOCH_OFFSET_S = 2_082_844_800

_TOP_LEVEL = {b"ftyp", b"moov", b"mdat", b"free", b"skip", b"wide", b"uuid", b"pnot", b"meta", b"styp"}
_CONTAINERS = {"moov", "trak", "mdia", "minf", "stbl", "edts", "dinf", "udta", "gmhd"}
_MAX_MOOV = 512 * 1024 * 1024


class Mp4Error(ValueError):
    """The file is not a readable ISO-BMFF file (not an MP4, truncated, inconsistent tables)."""


@dataclass(frozen=True)
class Box:
    """One box: ``type`` (4 chars), ``start`` (offset of its header), ``size`` (whole box,
    header included) and ``header`` (8, or 16 with a 64-bit size)."""

    type: str
    start: int
    size: int
    header: int

    @property
    def body(self) -> int:
        return self.start + self.header

    @property
    def end(self) -> int:
        return self.start + self.size


@dataclass(frozen=True)
class SampleTable:
    """Per-sample layout of a track; all arrays have shape (N,), int64.

    ``offsets``/``sizes`` in bytes, ``times``/``durations`` in media ticks (decode time)."""

    offsets: npt.NDArray[np.int64]
    sizes: npt.NDArray[np.int64]
    times: npt.NDArray[np.int64]
    durations: npt.NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.sizes.shape[0])


@dataclass(frozen=True)
class Track:
    """What the reader needs of one ``trak``."""

    track_id: int
    handler_type: str  # 'vide', 'soun', 'tmcd', 'meta', ...
    handler_name: str
    sample_format: str | None  # first stsd entry: 'avc1', 'hvc1', 'gpmd', 'tmcd', ...
    sample_entry: bytes  # body of the first stsd entry (after its 8-byte header)
    timescale: int  # media ticks per second (mdhd)
    duration: int  # media duration in ticks (mdhd)
    width: int  # tkhd presentation size in pixels (0 for non-visual tracks)
    height: int
    samples: SampleTable
    media_time: int = 0  # first edit's media time in ticks (elst), 0 without an edit list


@dataclass(frozen=True)
class Movie:
    """The parsed ``moov``: movie timescale/duration, creation time, tracks and udta boxes."""

    path: Path
    file_size: int
    timescale: int
    duration: int  # in movie ticks
    creation_time_1904: int | None  # seconds since 1904-01-01 UTC (None when 0 / unset)
    tracks: list[Track]
    udta: dict[str, bytes] = field(default_factory=dict)  # child box type -> body bytes
    boxes: list[Box] = field(default_factory=list)  # top-level boxes
    moov: Box | None = None


@dataclass(frozen=True)
class Timecode:
    """The first sample of a ``tmcd`` track: a frame counter since midnight.

    ``frame_number`` counts frames at the nominal rate ``frames_per_second`` (integer, e.g.
    30 for 29.97); ``timescale / frame_duration`` is the actual rate. ``drop_frame`` is the
    SMPTE drop-frame flag."""

    frame_number: int
    timescale: int
    frame_duration: int
    frames_per_second: int
    drop_frame: bool

    def hmsf(self) -> tuple[int, int, int, int]:
        """Hours, minutes, seconds, frames of the timecode label."""
        n = self.frames_per_second
        fn = self.frame_number
        if self.drop_frame and n in (30, 60):
            drop = 2 if n == 30 else 4
            per_10min = n * 600 - drop * 9
            per_min = n * 60 - drop
            d, m = divmod(fn, per_10min)
            fn += drop * 9 * d + (drop * ((m - drop) // per_min) if m > drop else 0)
        ff = fn % n
        total_s = fn // n
        return total_s // 3600 % 24, total_s // 60 % 60, total_s % 60, ff

    def seconds_of_day_ns(self) -> int:
        """Time of day of the label in ns: HH:MM:SS plus FF frames at the actual frame rate."""
        h, m, s, f = self.hmsf()
        return (h * 3600 + m * 60 + s) * 1_000_000_000 + f * self.frame_duration * 1_000_000_000 // max(
            self.timescale, 1
        )

    def __str__(self) -> str:
        h, m, s, f = self.hmsf()
        return f"{h:02d}:{m:02d}:{s:02d}{';' if self.drop_frame else ':'}{f:02d}"


# ------------------------------------------------------------------------------ boxes


def _read_header(buf: bytes | memoryview, pos: int, end: int, limit_for_size0: int) -> Box:
    if end - pos < 8:
        raise Mp4Error(f"truncated box header at byte {pos}")
    size, raw_type = struct.unpack_from(">I4s", buf, pos)
    header = 8
    if size == 1:
        if end - pos < 16:
            raise Mp4Error(f"truncated 64-bit box header at byte {pos}")
        (size,) = struct.unpack_from(">Q", buf, pos + 8)
        header = 16
    elif size == 0:
        size = limit_for_size0 - pos
    try:
        box_type = raw_type.decode("latin-1")
    except UnicodeDecodeError as e:  # pragma: no cover - latin-1 decodes every byte
        raise Mp4Error(f"bad box type at byte {pos}") from e
    if size < header:
        raise Mp4Error(f"box {box_type!r} at byte {pos} has invalid size {size}")
    return Box(box_type, pos, size, header)


def iter_boxes(buf: bytes | memoryview, start: int, end: int, *, base: int = 0) -> Iterator[Box]:
    """Child boxes of ``buf[start:end]`` (offsets reported relative to ``base``)."""
    pos = start
    while pos + 8 <= end:
        b = _read_header(buf, pos, end, end)
        if pos + b.size > end:
            raise Mp4Error(
                f"box {b.type!r} at byte {base + pos} claims {b.size} bytes but its parent ends "
                f"{end - pos} bytes later (truncated or corrupted)"
            )
        yield Box(b.type, base + pos, b.size, b.header)
        pos += b.size


def top_level_boxes(f: BinaryIO, file_size: int) -> list[Box]:
    """The top-level boxes of an open file (headers only; raises :class:`Mp4Error`)."""
    boxes: list[Box] = []
    pos = 0
    while pos < file_size:
        f.seek(pos)
        head = f.read(16)
        if len(head) < 8:
            if boxes:  # a few stray trailing bytes
                break
            raise Mp4Error("file too short to be an MP4")
        raw_type = head[4:8]
        if not boxes and raw_type not in _TOP_LEVEL:
            raise Mp4Error(f"not an MP4 (first box type {raw_type!r} is not an ISO-BMFF box)")
        if not all(32 <= c < 127 for c in raw_type):
            raise Mp4Error(f"corrupted box header at byte {pos} (type {raw_type!r})")
        b = _read_header(head, 0, len(head), file_size - pos)
        b = Box(b.type, pos, b.size, b.header)
        if b.end > file_size:
            raise Mp4Error(
                f"truncated: box {b.type!r} at byte {pos} claims {b.size} bytes, "
                f"only {file_size - pos} remain"
            )
        boxes.append(b)
        pos = b.end
    return boxes


def _children(moov: bytes, parent_body: int, parent_end: int) -> dict[str, list[tuple[int, int]]]:
    """Map child type -> list of (body_start, end) inside the in-memory ``moov`` bytes."""
    out: dict[str, list[tuple[int, int]]] = {}
    for b in iter_boxes(moov, parent_body, parent_end):
        out.setdefault(b.type, []).append((b.body, b.end))
    return out


def _first(ch: dict[str, list[tuple[int, int]]], key: str) -> tuple[int, int] | None:
    v = ch.get(key)
    return v[0] if v else None


def _full_box(buf: bytes, start: int) -> tuple[int, int]:
    """(version, flags) of a full box whose body starts at ``start``."""
    v = buf[start]
    flags = int.from_bytes(buf[start + 1 : start + 4], "big")
    return v, flags


def _parse_mvhd(buf: bytes, s: int) -> tuple[int, int, int]:
    version, _ = _full_box(buf, s)
    if version == 1:
        creation, _mod, timescale, duration = struct.unpack_from(">QQIQ", buf, s + 4)
    else:
        creation, _mod, timescale, duration = struct.unpack_from(">IIII", buf, s + 4)
    return creation, timescale, duration


def _parse_mdhd(buf: bytes, s: int) -> tuple[int, int]:
    version, _ = _full_box(buf, s)
    if version == 1:
        _c, _m, timescale, duration = struct.unpack_from(">QQIQ", buf, s + 4)
    else:
        _c, _m, timescale, duration = struct.unpack_from(">IIII", buf, s + 4)
    return timescale, duration


def _parse_tkhd(buf: bytes, s: int) -> tuple[int, int, int]:
    version, _ = _full_box(buf, s)
    if version == 1:
        track_id = struct.unpack_from(">I", buf, s + 4 + 16)[0]
        wh_at = s + 4 + 32 + 52
    else:
        track_id = struct.unpack_from(">I", buf, s + 4 + 8)[0]
        wh_at = s + 4 + 20 + 52
    w, h = struct.unpack_from(">II", buf, wh_at)
    return track_id, w >> 16, h >> 16


def _parse_hdlr(buf: bytes, s: int, e: int) -> tuple[str, str]:
    handler = buf[s + 8 : s + 12].decode("latin-1")
    raw_name = buf[s + 24 : e]
    # MP4 writes a NUL-terminated name; QuickTime a Pascal string (length byte first).
    if raw_name and raw_name[0] == len(raw_name) - 1 and raw_name[0] > 0:
        raw_name = raw_name[1:]
    name = raw_name.split(b"\x00", 1)[0].decode("latin-1").strip()
    return handler, name


def _parse_stsd(buf: bytes, s: int, e: int) -> tuple[str | None, bytes]:
    (count,) = struct.unpack_from(">I", buf, s + 4)
    if count == 0 or s + 16 > e:
        return None, b""
    size, fmt = struct.unpack_from(">I4s", buf, s + 8)
    body = buf[s + 16 : min(s + 8 + size, e)]
    return fmt.decode("latin-1"), bytes(body)


def _u32_table(buf: bytes, s: int, e: int, width: int, what: str) -> npt.NDArray[np.int64]:
    (count,) = struct.unpack_from(">I", buf, s + 4)
    need = s + 8 + count * width * 4
    if need > e:
        raise Mp4Error(f"{what} table declares {count} entries but the box is too short")
    return (
        np.frombuffer(buf, dtype=">u4", count=count * width, offset=s + 8)
        .astype(np.int64)
        .reshape(count, width)
    )


def _sample_table(buf: bytes, stbl: tuple[int, int], track_id: int) -> tuple[SampleTable, str | None, bytes]:
    ch = _children(buf, *stbl)
    fmt, entry = (None, b"")
    if (st := _first(ch, "stsd")) is not None:
        fmt, entry = _parse_stsd(buf, *st)
    empty = np.zeros(0, dtype=np.int64)
    sz = _first(ch, "stsz")
    if sz is None:
        return SampleTable(empty, empty, empty, empty), fmt, entry
    s, e = sz
    uniform, count = struct.unpack_from(">II", buf, s + 4)
    if uniform:
        sizes = np.full(count, uniform, dtype=np.int64)
    else:
        if s + 12 + 4 * count > e:
            raise Mp4Error(f"track {track_id}: stsz declares {count} samples but the box is too short")
        sizes = np.frombuffer(buf, dtype=">u4", count=count, offset=s + 12).astype(np.int64)
    if (co := _first(ch, "stco")) is not None:
        chunk_offsets = _u32_table(buf, *co, 1, "stco")[:, 0]
    elif (co := _first(ch, "co64")) is not None:
        s, e = co
        (n,) = struct.unpack_from(">I", buf, s + 4)
        if s + 8 + 8 * n > e:
            raise Mp4Error(f"track {track_id}: co64 table is too short")
        chunk_offsets = np.frombuffer(buf, dtype=">u8", count=n, offset=s + 8).astype(np.int64)
    else:
        raise Mp4Error(f"track {track_id}: no chunk offset table (stco/co64)")
    stsc = _u32_table(buf, *ch["stsc"][0], 3, "stsc") if "stsc" in ch else np.array([[1, count, 1]])
    offsets = np.zeros(count, dtype=np.int64)
    i = 0
    n_chunks = len(chunk_offsets)
    for k in range(len(stsc)):
        first = int(stsc[k, 0]) - 1
        last = int(stsc[k + 1, 0]) - 1 if k + 1 < len(stsc) else n_chunks
        per = int(stsc[k, 1])
        for c in range(first, min(last, n_chunks)):
            if i >= count:
                break
            n = min(per, count - i)
            off = chunk_offsets[c] + np.concatenate(([0], np.cumsum(sizes[i : i + n - 1])))
            offsets[i : i + n] = off
            i += n
    if i < count:
        raise Mp4Error(f"track {track_id}: sample-to-chunk table covers {i} of {count} samples")
    durations = np.zeros(count, dtype=np.int64)
    if (tt := _first(ch, "stts")) is not None:
        stts = _u32_table(buf, *tt, 2, "stts")
        d = np.repeat(stts[:, 1], stts[:, 0])[:count]
        durations[: len(d)] = d
    times = np.concatenate(([0], np.cumsum(durations)[:-1])).astype(np.int64) if count else empty
    return SampleTable(offsets, sizes, times, durations), fmt, entry


def _parse_elst(buf: bytes, s: int) -> int:
    version, _ = _full_box(buf, s)
    (n,) = struct.unpack_from(">I", buf, s + 4)
    pos = s + 8
    for _ in range(n):
        if version == 1:
            _dur, media_time = struct.unpack_from(">Qq", buf, pos)
            pos += 20
        else:
            _dur, media_time = struct.unpack_from(">Ii", buf, pos)
            pos += 12
        if media_time >= 0:  # skip empty edits
            return int(media_time)
    return 0


def _parse_trak(buf: bytes, s: int, e: int) -> Track:
    ch = _children(buf, s, e)
    track_id, width, height = (0, 0, 0)
    if (tk := _first(ch, "tkhd")) is not None:
        track_id, width, height = _parse_tkhd(buf, tk[0])
    media_time = 0
    if (ed := _first(ch, "edts")) is not None:
        el = _first(_children(buf, *ed), "elst")
        if el is not None:
            media_time = _parse_elst(buf, el[0])
    md = _first(ch, "mdia")
    if md is None:
        raise Mp4Error(f"track {track_id} has no mdia box")
    mch = _children(buf, *md)
    timescale, duration = (0, 0)
    if (mh := _first(mch, "mdhd")) is not None:
        timescale, duration = _parse_mdhd(buf, mh[0])
    handler, name = ("", "")
    if (hd := _first(mch, "hdlr")) is not None:
        handler, name = _parse_hdlr(buf, *hd)
    table: SampleTable | None = None
    fmt: str | None = None
    entry = b""
    if (mi := _first(mch, "minf")) is not None:
        stbl = _first(_children(buf, *mi), "stbl")
        if stbl is not None:
            table, fmt, entry = _sample_table(buf, stbl, track_id)
    if table is None:
        z = np.zeros(0, dtype=np.int64)
        table = SampleTable(z, z, z, z)
    return Track(track_id, handler, name, fmt, entry, timescale, duration, width, height, table, media_time)


def read_movie(path: str | os.PathLike[str]) -> Movie:
    """Parse the box structure and ``moov`` of ``path``.

    Raises :class:`Mp4Error` when the file is empty, is not an ISO-BMFF file, is truncated
    (a box runs past the end, or ``moov`` is missing) or has inconsistent sample tables."""
    p = Path(path)
    file_size = p.stat().st_size
    if file_size == 0:
        raise Mp4Error("empty file (0 bytes)")
    with open(p, "rb") as f:
        boxes = top_level_boxes(f, file_size)
        moov_box = next((b for b in boxes if b.type == "moov"), None)
        if moov_box is None:
            raise Mp4Error("no moov box (truncated, or the recording was not finalized)")
        if moov_box.size > _MAX_MOOV:
            raise Mp4Error(f"moov box of {moov_box.size} bytes is implausibly large")
        f.seek(moov_box.body)
        moov = f.read(moov_box.size - moov_box.header)
    if len(moov) != moov_box.size - moov_box.header:
        raise Mp4Error("truncated moov box")
    try:
        ch = _children(moov, 0, len(moov))
        creation, timescale, duration = (0, 0, 0)
        if (mv := _first(ch, "mvhd")) is not None:
            creation, timescale, duration = _parse_mvhd(moov, mv[0])
        tracks = [_parse_trak(moov, s, e) for s, e in ch.get("trak", [])]
        udta: dict[str, bytes] = {}
        for s, e in ch.get("udta", []):
            for b in iter_boxes(moov, s, e):
                udta.setdefault(b.type, moov[b.body : b.end])
    except struct.error as ex:
        raise Mp4Error(f"corrupted moov box ({ex})") from ex
    tracks = [_check_in_file(t, file_size) for t in tracks]
    return Movie(p, file_size, timescale, duration, creation or None, tracks, udta, boxes, moov_box)


def _check_in_file(t: Track, file_size: int) -> Track:
    st = t.samples
    if len(st) and int((st.offsets + st.sizes).max()) > file_size:
        bad = int(np.argmax(st.offsets + st.sizes > file_size))
        raise Mp4Error(
            f"truncated: track {t.track_id} ({t.handler_type}) sample {bad} lies past the end of the file"
        )
    return t


def telemetry_track(movie: Movie) -> Track | None:
    """The GPMF telemetry track: handler 'meta' with sample format 'gpmd' (None if absent)."""
    for t in movie.tracks:
        if t.sample_format == "gpmd" and t.handler_type == "meta":
            return t
    for t in movie.tracks:  # some remuxers rewrite the handler; the sample format decides
        if t.sample_format == "gpmd":
            return t
    return None


def read_sample(f: BinaryIO, table: SampleTable, i: int) -> bytes:
    """Bytes of sample ``i`` of a track from an open file."""
    f.seek(int(table.offsets[i]))
    n = int(table.sizes[i])
    data = f.read(n)
    if len(data) != n:
        raise Mp4Error(f"truncated: sample {i} has {len(data)} of {n} bytes")
    return data


@dataclass(frozen=True)
class TelemetryPayload:
    """One ``gpmd`` sample: its bytes, and its time and duration in the track's ticks."""

    index: int
    data: bytes
    time: int  # media ticks, edit-list offset removed (movie time)
    duration: int
    timescale: int

    @property
    def time_ns(self) -> int:
        return self.time * 1_000_000_000 // self.timescale

    @property
    def duration_ns(self) -> int:
        return self.duration * 1_000_000_000 // self.timescale


def telemetry_payloads(movie: Movie) -> Iterator[TelemetryPayload]:
    """Every payload of the GPMF track in order (raises :class:`Mp4Error` without one)."""
    t = telemetry_track(movie)
    if t is None:
        raise Mp4Error("no GPMF telemetry track (handler 'meta', sample format 'gpmd')")
    ts = t.timescale or 1000
    with open(movie.path, "rb") as f:
        for i in range(len(t.samples)):
            yield TelemetryPayload(
                i,
                read_sample(f, t.samples, i),
                int(t.samples.times[i]) - t.media_time,
                int(t.samples.durations[i]),
                ts,
            )


def read_timecode(movie: Movie) -> Timecode | None:
    """The first frame's timecode from the ``tmcd`` track (None without one)."""
    t = next((t for t in movie.tracks if t.sample_format == "tmcd" or t.handler_type == "tmcd"), None)
    if t is None or not len(t.samples) or t.sample_format != "tmcd":
        return None
    e = t.sample_entry
    # sample entry: 6 reserved + 2 data ref index, then reserved(4) flags(4) timescale(4)
    # frame duration(4) number of frames(1)
    if len(e) < 8 + 17:
        return None
    flags, timescale, frame_duration, nframes = struct.unpack_from(">IIIB", e, 12)
    with open(movie.path, "rb") as f:
        raw = read_sample(f, t.samples, 0)
    if len(raw) < 4:
        return None
    (frame_number,) = struct.unpack_from(">I", raw, 0)
    # The nominal rate comes from timescale / frame duration: GoPro writes 29 (not 30) in the
    # number-of-frames byte of 29.97 fps files, while ffmpeg and QuickTime count 30 per second.
    if frame_duration:
        nframes = round(timescale / frame_duration)
    if nframes <= 0:
        return None
    return Timecode(frame_number, timescale, frame_duration, nframes, bool(flags & 1))
