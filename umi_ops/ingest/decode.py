"""Decoding a recording once at ingest, and only the frames anything needs.

:func:`recording_frames` yields ``(index, frame)`` for a recording's chapter files in order, ``index`` counting the
recording's frames (display order, continuing across chapters). Given ``keep_every`` k > 1 (the proxy keeps every
k-th frame, :func:`umi_ops.ingest.proxy.proxy_step`), an H.264 frame whose index is not a multiple of k is not
decoded at all when the stream itself marks it as a non-reference picture (``nal_ref_idc`` 0 in its slice headers:
no other frame is predicted from it, so leaving it out changes no other frame's pixels). Whether that saves
anything depends on how the camera encodes: x264's defaults (3 B-frames, B-pyramid), as the virtual HERO9 writes,
make every odd frame such a picture, so at 59.94 fps with a 30 fps proxy half the frames are never decoded; a
stream of I and P frames only has none and is decoded frame by frame as before. HEVC files are decoded frame by
frame (their non-reference pictures are only so within a temporal sub-layer). A frame's number comes from its time
stamp, counted from the file's first packet (its first frame shown, an I-frame, in the closed-GOP streams cameras
and x264 write); were a frame the proxy keeps ever left out, the proxy says so and the video fails with that error
(:meth:`umi_ops.ingest.proxy.ProxyWriter.add`), never a silent shift of frames.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av

__all__ = ["DECODE_THREADS", "EVERY_FRAME", "Decoded", "h264_is_reference", "recording_frames"]

#: ``UMI_DECODE_EVERY_FRAME=1``: decode every frame all the same (to compare, as for a stream of I and P frames only,
#: or where a stream's non-reference marks are not to be trusted).
EVERY_FRAME = os.environ.get("UMI_DECODE_EVERY_FRAME", "") not in ("", "0")

#: Decoder threads for a recording at ingest (FFmpeg's frame and slice threads). More than the cores: while ingest's
#: own thread resizes a frame and the proxy's encoder codes another, the decoder has frames in flight to fill the
#: cores with (2.7K at 59.94 fps on 2 cores, decode + resize + encode: about 10 % faster than FFmpeg's automatic
#: count, the decoding alone 2 %). The decoded pictures do not depend on it.
DECODE_THREADS = 8

_H264_SLICE_TYPES = (1, 5)  # coded slice of a non-IDR / an IDR picture


def h264_is_reference(data: bytes | memoryview, length_size: int = 4) -> bool | None:
    """Whether the H.264 access unit ``data`` (length-prefixed NAL units, as MP4 stores them) is a reference
    picture: the ``nal_ref_idc`` of its first slice NAL unit is not 0. None when it holds no slice."""
    buf = memoryview(data)
    pos = 0
    while pos + length_size < len(buf):
        n = int.from_bytes(buf[pos:pos + length_size], "big")
        header = buf[pos + length_size]
        if header & 0x1F in _H264_SLICE_TYPES:
            return bool(header >> 5 & 3)
        if n <= 0:
            return None
        pos += length_size + n
    return None


def _avcc_length_size(stream: av.video.stream.VideoStream) -> int | None:
    """The NAL length size of an H.264 stream stored as MP4 does (avcC extradata), else None."""
    if stream.codec_context.name != "h264":
        return None
    extra = stream.codec_context.extradata
    if not extra or len(extra) < 5 or extra[0] != 1:
        return None
    return (extra[4] & 3) + 1


@dataclass
class Decoded:
    """What :func:`recording_frames` did: frames decoded, and frames left out (non-reference, not kept)."""

    decoded: int = 0
    skipped: int = 0
    frames: int = 0  # the recording's frames seen (one packet each)


def recording_frames(paths: Sequence[str | Path], keep_every: int = 1, threads: int = DECODE_THREADS,
                     stats: Decoded | None = None) -> Iterator[tuple[int, av.VideoFrame]]:
    """``(index, frame)`` of a recording's frames, in display order, the chapter files ``paths`` one after the
    other (see the module docstring for which frames are left out when ``keep_every`` > 1). ``stats``, when given,
    is filled in as the frames go."""
    stats = stats if stats is not None else Decoded()
    for path in paths:
        base = stats.frames
        yield from _file_frames(Path(path), base, keep_every, threads, stats)


def _file_frames(path: Path, base: int, keep_every: int, threads: int,
                 stats: Decoded) -> Iterator[tuple[int, av.VideoFrame]]:
    """:func:`recording_frames` of one file whose first frame is the recording's frame ``base``."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        stream.codec_context.thread_count = threads
        length_size = _avcc_length_size(stream) if keep_every > 1 and not EVERY_FRAME else None
        rate, tb = stream.average_rate or stream.guessed_rate, stream.time_base
        ticks = 1 / (Fraction(rate) * Fraction(tb)) if rate and tb else None  # time stamp units a frame
        pts0: int | None = None  # the first packet's: the first frame shown
        n_packets = 0
        next_index = 0
        for packet in container.demux(stream):
            if packet.size:
                n_packets += 1
                pts0 = packet.pts if pts0 is None else pts0
                k = _index(packet.pts, pts0, ticks)
                if (length_size is not None and k is not None and k > 0 and k % keep_every
                        and h264_is_reference(memoryview(packet), length_size) is False):
                    stats.skipped += 1
                    continue
            # (a packet of size 0 flushes the decoder at the end: it gives back the frames it holds)
            for frame in stream.decode(packet):
                k = _index(frame.pts, pts0, ticks)
                k = next_index if k is None or k < next_index else k  # no usable time stamp: the next frame
                next_index = k + 1
                stats.decoded += 1
                yield base + k, frame
        stats.frames += n_packets


def _index(pts: int | None, pts0: int | None, ticks: Fraction | None) -> int | None:
    """The frame number a time stamp stands for (None when it cannot be told)."""
    if pts is None or pts0 is None or ticks is None:
        return None
    return round((pts - pts0) / ticks)
