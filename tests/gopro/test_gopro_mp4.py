"""The ISO-BMFF box walker: sample tables (stco and co64), timecodes, box headers."""

from __future__ import annotations

import io
import struct
from pathlib import Path

import numpy as np
import pytest

from umi_ops.gopro.mp4 import (
    MP4_EPOCH_OFFSET_S,
    Mp4Error,
    Timecode,
    iter_boxes,
    read_movie,
    telemetry_track,
    top_level_boxes,
)
from umi_ops.gopro.reader import read_gopro


def _box(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I4s", 8 + len(body), kind) + body


def _stco_to_co64(buf: bytes, start: int, end: int) -> bytes:
    out = b""
    for b in iter_boxes(buf, start, end):
        if b.type in ("moov", "trak", "mdia", "minf", "stbl"):
            out += _box(b.type.encode(), _stco_to_co64(buf, b.body, b.end))
        elif b.type == "stco":
            (n,) = struct.unpack_from(">I", buf, b.body + 4)
            offs = np.frombuffer(buf, ">u4", n, b.body + 8).astype(">u8")
            out += _box(b"co64", buf[b.body : b.body + 8] + offs.tobytes())
        else:
            out += buf[b.start : b.end]
    return out


def test_co64_gives_the_same_sample_offsets(written, tmp_path: Path) -> None:
    data = written.path.read_bytes()
    with open(written.path, "rb") as f:
        boxes = top_level_boxes(f, len(data))
    moov = boxes[-1]
    assert moov.type == "moov"
    converted = tmp_path / "co64.MP4"
    converted.write_bytes(data[: moov.start] + _stco_to_co64(data, moov.start, moov.end))
    a, b = read_movie(written.path), read_movie(converted)
    assert b"co64" in converted.read_bytes() and b"stco" not in converted.read_bytes()[moov.start :]
    for ta, tb in zip(a.tracks, b.tracks, strict=True):
        assert np.array_equal(ta.samples.offsets, tb.samples.offsets)
        assert np.array_equal(ta.samples.sizes, tb.samples.sizes)
    g = read_gopro(converted)
    assert g.serial == "C3441325123456" and g.accl is not None and len(g.accl) == len(written.accl)


def test_movie_header_and_tracks(written, synth) -> None:
    m = read_movie(written.path)
    assert m.creation_time_1904 == synth.start_ns // 1_000_000_000 + MP4_EPOCH_OFFSET_S
    kinds = {t.handler_type: t.sample_format for t in m.tracks}
    assert kinds == {"vide": "avc1", "meta": "gpmd", "tmcd": "tmcd"}
    video = next(t for t in m.tracks if t.handler_type == "vide")
    assert (video.width, video.height, len(video.samples)) == (64, 48, 90)
    assert np.all(np.diff(video.samples.times) == 1001) and video.timescale == 30000
    assert np.all(np.diff(video.samples.offsets) > 0)


def test_timecode_labels() -> None:
    assert str(Timecode(2100244, 90000, 3003, 30, False)) == "19:26:48:04"  # karma.mp4's tmcd
    assert Timecode(17982, 30000, 1001, 30, True).hmsf() == (0, 10, 0, 0)  # drop frame, 10 min
    assert Timecode(1800, 30000, 1001, 30, True).hmsf() == (0, 1, 0, 2)  # 00:01:00;02
    tc = Timecode(30 * 60 + 15, 30000, 1001, 30, False)  # 00:01:00:15
    assert tc.seconds_of_day_ns() == 60 * 1_000_000_000 + 15 * 1001 * 1_000_000_000 // 30000


def test_box_headers_64_bit_size_and_overruns() -> None:
    ftyp = _box(b"ftyp", b"isom\x00\x00\x02\x00")
    big = struct.pack(">I4sQ", 1, b"free", 24) + b"\x00" * 8
    f = io.BytesIO(ftyp + big)
    boxes = top_level_boxes(f, len(ftyp + big))
    assert [(b.type, b.size, b.header) for b in boxes] == [("ftyp", 16, 8), ("free", 24, 16)]
    with pytest.raises(Mp4Error, match="truncated"):
        top_level_boxes(io.BytesIO(ftyp + big[:-4]), len(ftyp + big) - 4)
    parent = _box(b"udta", struct.pack(">I4s", 64, b"GPMF"))
    with pytest.raises(Mp4Error, match="claims 64 bytes"):
        list(iter_boxes(parent, 8, len(parent)))
    with pytest.raises(Mp4Error, match="not an MP4"):
        top_level_boxes(io.BytesIO(b"hello, this is plain text"), 25)


def test_writer_patches_handler_and_sample_format(written, tmp_path: Path) -> None:
    """If a muxer labels the data track differently, the writer's moov patch restores meta/gpmd."""
    from umi_ops.gopro.writer import _patch_moov

    data = written.path.read_bytes()
    with open(written.path, "rb") as f:
        moov = top_level_boxes(f, len(data))[-1]
    body = bytearray(data[moov.body : moov.end])
    trak = [b for b in iter_boxes(bytes(body), 0, len(body)) if b.type == "trak"][1]
    mdia = next(b for b in iter_boxes(bytes(body), trak.body, trak.end) if b.type == "mdia")
    kids = {b.type: b for b in iter_boxes(bytes(body), mdia.body, mdia.end)}
    body[kids["hdlr"].body + 8 : kids["hdlr"].body + 12] = b"data"
    stbl = next(b for b in iter_boxes(bytes(body), kids["minf"].body, kids["minf"].end) if b.type == "stbl")
    stsd = next(b for b in iter_boxes(bytes(body), stbl.body, stbl.end) if b.type == "stsd")
    body[stsd.body + 12 : stsd.body + 16] = b"mp4s"
    broken, fixed = tmp_path / "broken.MP4", tmp_path / "fixed.MP4"
    broken.write_bytes(data[: moov.body] + bytes(body))
    assert telemetry_track(read_movie(broken)) is None
    fixed.write_bytes(data[: moov.start] + _box(b"moov", _patch_moov(bytes(body), 1, "C123", "HERO9 Black")))
    m = read_movie(fixed)
    t = telemetry_track(m)
    assert t is not None and (t.handler_type, t.sample_format) == ("meta", "gpmd")
    assert m.udta["GPMF"].count(b"CASN") == 1  # the existing GPMF box is replaced, not duplicated
    assert read_gopro(fixed).serial == "C123"
