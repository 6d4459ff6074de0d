"""Write MP4 files that look like GoPro HERO9 Black recordings (for synthetic sessions).

:func:`write_gopro_mp4` streams RGB frames into H.264 (PyAV/libx264, yuv420p) and adds what a
HERO9 Black writes and UMI's pipeline reads:

- a GPMF telemetry track (handler ``meta``, sample format ``gpmd``, timescale 1000), one
  payload per 1.001 s (1 s for non-NTSC rates) interleaved with the video, each a ``DEVC``
  with ``DVID``/``DVNM`` and one ``STRM`` per sensor: ``STMP`` (µs), ``TSMP`` (running total),
  ``STNM``, ``ORIN`` "ZXY", ``SIUN``, ``SCAL`` and int16 samples quantized through ``SCAL``
  (``round(value * SCAL)``, saturating at the int16 range as the sensor does);
  ACCL and GYRO in the camera's stored axis order (the exact inverse of the reader's
  mapping), and SHUT (a constant, synthetic 1/(2 fps) exposure per frame) whose ``STMP``
  marks the first frame, so readers align the IMU to the video as on a real camera;
- ``moov/udta/GPMF`` with the serial (``CASN``), model (``MINF``) and UMI's recording settings (lens
  ``VFOV`` W, stabilization ``EISE`` N: what ``umi check`` reads), added after muxing by
  rewriting the ``moov`` box, which ffmpeg writes last (no chunk offset moves);
- the creation time (``mvhd``, whole seconds) and a ``tmcd`` timecode track holding the first
  frame's time of day (one frame resolution).

With ``telemetry=False`` it writes a phone-style MP4 (video only, creation time, no ``gpmd``
track, no ``udta/GPMF``, no timecode). The file appears atomically: it is written as
``.NAME.partial`` in the target folder, fsynced and renamed.
"""

from __future__ import annotations

import datetime as _dt
import os
import struct
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import numpy.typing as npt

from umi_ops.gopro.klv import encode_nested, encode_numeric, encode_string
from umi_ops.gopro.mp4 import Box, iter_boxes, top_level_boxes
from umi_ops.gopro.reader import camera_from_stored

__all__ = [
    "HERO9_ACCL_SCAL",
    "HERO9_GYRO_SCAL",
    "HERO9_ORIN",
    "ImuSeries",
    "write_gopro_mp4",
]

#: HERO9 Black accelerometer and gyroscope SCAL (counts per m/s² and per rad/s).
HERO9_ACCL_SCAL = 417
HERO9_GYRO_SCAL = 939
#: HERO9 Black stored axis order of ACCL and GYRO.
HERO9_ORIN = "ZXY"
#: STMP of the first video frame in µs (real cameras start their stream clock shortly before).
_STMP_ORIGIN_US = 80_000
_NS = 1_000_000_000


@dataclass(frozen=True)
class ImuSeries:
    """IMU samples to write: ``t_ns`` (N,) int64 ns relative to the first video frame (sorted,
    may start before it), ``xyz`` (N, 3) float64 in the OpenCV camera frame, m/s² or rad/s."""

    t_ns: npt.NDArray[np.int64]
    xyz: npt.NDArray[np.float64]

    def __post_init__(self) -> None:
        t = np.asarray(self.t_ns)
        x = np.asarray(self.xyz)
        if t.ndim != 1 or t.dtype.kind not in "iu":
            raise ValueError(f"t_ns must be a 1-D integer array, got shape {t.shape} dtype {t.dtype}")
        if x.shape != (t.shape[0], 3):
            raise ValueError(f"xyz must have shape ({t.shape[0]}, 3), got {x.shape}")
        if t.shape[0] and np.any(np.diff(t) <= 0):
            raise ValueError("t_ns must be strictly increasing")
        if not np.all(np.isfinite(x)):
            raise ValueError("xyz must be finite")
        object.__setattr__(self, "t_ns", t.astype(np.int64))
        object.__setattr__(self, "xyz", x.astype(np.float64))

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])


def _quantize(xyz_cam: npt.NDArray[np.float64], scal: int) -> npt.NDArray[np.int16]:
    """Camera frame (N, 3) -> stored int16 counts (N, 3) in HERO9's ORIN order."""
    m = camera_from_stored(HERO9_ORIN)  # cam = m @ stored, m orthogonal
    stored = xyz_cam @ m  # row-wise stored = m.T @ cam
    counts = np.round(stored * scal)
    return np.clip(counts, -32768, 32767).astype(np.int16)


def _strm(
    stmp_us: int, tsmp: int, stnm: str, extra: list[bytes], key: str, type_char: str, data: npt.ArrayLike
) -> bytes:
    return encode_nested(
        "STRM",
        [
            encode_numeric("STMP", "J", np.array([stmp_us], dtype=np.uint64)),
            encode_numeric("TSMP", "L", np.array([tsmp], dtype=np.uint32)),
            encode_string("STNM", stnm),
            *extra,
            encode_numeric(key, type_char, data),
        ],
    )


@dataclass
class _Sensor:
    key: str
    stnm: str
    unit: str
    scal: int
    t_ns: npt.NDArray[np.int64]
    counts: npt.NDArray[np.int16]
    cursor: int = 0
    total: int = 0

    def take(self, end_ns: int | None) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int16]]:
        stop = len(self.t_ns) if end_ns is None else int(np.searchsorted(self.t_ns, end_ns, side="left"))
        t, c = self.t_ns[self.cursor : stop], self.counts[self.cursor : stop]
        self.cursor = max(self.cursor, stop)
        self.total += len(t)
        return t, c


class _Telemetry:
    """Builds one GPMF payload per payload period as the video advances."""

    def __init__(self, fps: Fraction, model: str, accl: ImuSeries, gyro: ImuSeries, readout_s: float = 0.0) -> None:
        self.readout_s = float(readout_s)
        self.period_ms = 1001 if fps.denominator == 1001 else 1000
        self.fps = fps
        self.model = model
        t_min = min(int(accl.t_ns[0]), int(gyro.t_ns[0]), 0)
        self.origin_us = _STMP_ORIGIN_US + (-t_min + 999) // 1000
        self.sensors = [
            _Sensor(
                "ACCL",
                "Accelerometer",
                "m/s²",
                HERO9_ACCL_SCAL,
                accl.t_ns,
                _quantize(accl.xyz, HERO9_ACCL_SCAL),
            ),
            _Sensor(
                "GYRO", "Gyroscope", "rad/s", HERO9_GYRO_SCAL, gyro.t_ns, _quantize(gyro.xyz, HERO9_GYRO_SCAL)
            ),
        ]
        self.next_payload = 0
        self.frames_total = 0

    def _stmp(self, t_ns: int) -> int:
        return self.origin_us + round(t_ns / 1000)

    def frame_time_ns(self, i: int) -> int:
        return i * _NS * self.fps.denominator // self.fps.numerator

    def payload(self, k: int, n_frames_known: int | None, last: bool) -> tuple[bytes, int, int]:
        """Payload k as (bytes, pts_ms, duration_ms); ``last`` takes every remaining sample."""
        start_ms = k * self.period_ms
        end_ns = None if last else (k + 1) * self.period_ms * 1_000_000
        streams: list[bytes] = []
        for s in self.sensors:
            t, c = s.take(end_ns)
            if not len(t):
                continue
            extra = [
                encode_string("ORIN", HERO9_ORIN),
                encode_string("SIUN", s.unit),
                encode_numeric("SCAL", "s", np.array([s.scal], dtype=np.int16)),
            ]
            streams.append(_strm(self._stmp(int(t[0])), s.total, s.stnm, extra, s.key, "s", c))
        # Frames whose time falls in this payload's interval.
        f0 = -(-start_ms * 1_000_000 * self.fps.numerator // (_NS * self.fps.denominator))
        if last and n_frames_known is not None:
            f1 = n_frames_known
        else:
            end = (k + 1) * self.period_ms * 1_000_000
            f1 = -(-end * self.fps.numerator // (_NS * self.fps.denominator))
            if n_frames_known is not None:
                f1 = min(f1, n_frames_known)
        if f1 > f0 and self.readout_s > 0:  # a rolling shutter's readout, as HERO7 and later cameras write it
            streams.append(_strm(self._stmp(self.frame_time_ns(f0)), self.frames_total + f1 - f0,
                                 "Sensor read out time", [], "SROT", "f",
                                 np.full(f1 - f0, self.readout_s * 1e3, dtype=np.float32)))
        if f1 > f0:
            self.frames_total += f1 - f0
            shut = np.full(f1 - f0, float(1 / (2 * self.fps)), dtype=np.float32)
            streams.append(
                _strm(
                    self._stmp(self.frame_time_ns(f0)),
                    self.frames_total,
                    "Exposure time (shutter speed)",
                    [encode_string("SIUN", "s")],
                    "SHUT",
                    "f",
                    shut,
                )
            )
        devc = encode_nested(
            "DEVC",
            [
                encode_numeric("DVID", "L", np.array([1], dtype=np.uint32)),
                encode_string("DVNM", self.model),
                *streams,
            ],
        )
        dur = self.period_ms
        if last and n_frames_known is not None:
            end_ms = round(n_frames_known * 1000 * self.fps.denominator / self.fps.numerator)
            dur = max(1, end_ms - start_ms)
        return devc, start_ms, dur


def _timecode(start_time_ns: int, fps: Fraction) -> str:
    """HH:MM:SS:FF of the first frame: time of day, FF whole frames into the second."""
    tod = start_time_ns % (86_400 * _NS)
    sec, frac = divmod(tod, _NS)
    # whole frames, with 1 us of slack so a start on the frame grid (ns-truncated) keeps its frame
    ff = (frac + 1_000) * fps.numerator // (_NS * fps.denominator)
    return f"{sec // 3600:02d}:{sec // 60 % 60:02d}:{sec % 60:02d}:{ff:02d}"


def _creation_time(start_time_ns: int) -> str:
    t = _dt.datetime.fromtimestamp(start_time_ns // _NS, tz=_dt.UTC)
    return t.strftime("%Y-%m-%dT%H:%M:%S.000000Z")


# ------------------------------------------------------------------------------ moov patching


def _box(box_type: str, body: bytes) -> bytes:
    return struct.pack(">I4s", 8 + len(body), box_type.encode("latin-1")) + body


def _gpmf_udta_body(serial: str, model: str) -> bytes:
    return encode_nested(
        "DEVC",
        [
            encode_numeric("DVID", "L", np.array([1], dtype=np.uint32)),
            encode_string("DVNM", "Global Settings"),
            encode_string("CASN", serial),
            encode_string("MINF", model),
            encode_string("VFOV", "W"),  # the lens as UMI sets it: Wide (the Max Lens Mod's fisheye) ...
            encode_string("EISE", "N"),  # ... with HyperSmooth off (SLAM needs the unstabilized image)
        ],
    )


def _rebuild(buf: bytes, start: int, end: int, edit: Callable[[Box, bytes], bytes | None]) -> bytes:
    """Children of ``buf[start:end]`` re-serialized, each passed through ``edit`` first."""
    out: list[bytes] = []
    for b in iter_boxes(buf, start, end):
        raw = buf[b.start : b.end]
        new = edit(b, raw)
        out.append(raw if new is None else new)
    return b"".join(out)


def _patch_moov(moov_body: bytes, data_track_index: int | None, serial: str, model: str) -> bytes:
    """New moov body: udta gets a GPMF box; the data track's hdlr/stsd say 'meta'/'gpmd'."""
    trak_i = -1

    def fix_trak(raw: bytes) -> bytes:
        """Same-size edits, if needed: mdia/hdlr handler type 'meta', stbl/stsd format 'gpmd'."""
        buf = bytearray(raw)

        def child(start: int, end: int, kind: str) -> Box | None:
            return next((c for c in iter_boxes(raw, start, end) if c.type == kind), None)

        mdia = child(8, len(raw), "mdia")
        if mdia is None:
            return raw
        hdlr = child(mdia.body, mdia.end, "hdlr")
        if hdlr is not None:
            buf[hdlr.body + 8 : hdlr.body + 12] = b"meta"  # version/flags(4), pre_defined(4), type
        minf = child(mdia.body, mdia.end, "minf")
        stbl = child(minf.body, minf.end, "stbl") if minf is not None else None
        stsd = child(stbl.body, stbl.end, "stsd") if stbl is not None else None
        if stsd is not None:
            buf[stsd.body + 12 : stsd.body + 16] = b"gpmd"  # version/flags, count, entry size, format
        return bytes(buf)

    def edit(b: Box, raw: bytes) -> bytes | None:
        nonlocal trak_i
        if b.type == "trak":
            trak_i += 1
            if trak_i == data_track_index:
                return fix_trak(raw)
        if b.type == "udta":
            kids = _rebuild(raw, b.header, len(raw), lambda c, r: b"" if c.type == "GPMF" else None)
            return _box("udta", kids + _box("GPMF", _gpmf_udta_body(serial, model)))
        return None

    body = _rebuild(moov_body, 0, len(moov_body), edit)
    if not any(b.type == "udta" for b in iter_boxes(body, 0, len(body))):
        body += _box("udta", _box("GPMF", _gpmf_udta_body(serial, model)))
    return body


def _add_udta_gpmf(path: Path, data_track_index: int | None, serial: str, model: str) -> None:
    """Rewrite the final ``moov`` in place with ``udta/GPMF`` added (only moov is read)."""
    size = path.stat().st_size
    with open(path, "r+b") as f:
        boxes = top_level_boxes(f, size)
        if not boxes or boxes[-1].type != "moov":
            raise RuntimeError(f"{path}: expected moov to be the last box, got {[b.type for b in boxes]}")
        moov = boxes[-1]
        f.seek(moov.body)
        body = _patch_moov(f.read(moov.size - moov.header), data_track_index, serial, model)
        f.seek(moov.start)
        f.truncate()
        f.write(_box("moov", body))


# ------------------------------------------------------------------------------ writer


def _frames_checked(
    frames: Iterable[npt.NDArray[np.uint8]], width: int, height: int
) -> Iterator[npt.NDArray[np.uint8]]:
    for i, fr in enumerate(frames):
        a = np.asarray(fr)
        if a.shape != (height, width, 3) or a.dtype != np.uint8:
            raise ValueError(f"frame {i}: expected ({height}, {width}, 3) uint8 RGB, got {a.shape} {a.dtype}")
        yield a


def _checked_args(fps: Fraction, width: int, height: int, start_time_ns: int, telemetry: bool, serial: str,
                  accl: ImuSeries, gyro: ImuSeries) -> int:
    """Raise ValueError for an impossible request; the start time as an int."""
    if fps <= 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    if width <= 0 or height <= 0 or width % 2 or height % 2:
        raise ValueError(f"width and height must be positive and even (yuv420p), got {width}x{height}")
    if not isinstance(start_time_ns, int | np.integer) or start_time_ns < 0:
        raise ValueError(f"start_time_ns must be a non-negative int (ns since 1970), got {start_time_ns!r}")
    if telemetry:
        if not serial or not serial.isascii():
            raise ValueError(f"serial must be a non-empty ASCII string, got {serial!r}")
        if not len(accl) or not len(gyro):
            raise ValueError("accl and gyro must hold samples when telemetry=True")
    return int(start_time_ns)


def _publish(tmp: Path, out_path: Path) -> None:
    """Make the finished ``tmp`` durable and rename it to ``out_path`` (atomic; the folder synced too)."""
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(tmp, out_path)
    dir_fd = os.open(out_path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def write_gopro_mp4(
    path: str | os.PathLike[str],
    frames: Iterable[npt.NDArray[np.uint8]],
    *,
    fps: Fraction,
    width: int,
    height: int,
    accl: ImuSeries,
    gyro: ImuSeries,
    serial: str,
    model: str = "HERO9 Black",
    start_time_ns: int,
    crf: int = 23,
    bitrate: int | None = None,
    readout_s: float = 0.0,
    preset: str = "veryfast",
    telemetry: bool = True,
    on_frame: Callable[[int], None] | None = None,
) -> Path:
    """Write ``frames`` ((H, W, 3) uint8 RGB, streamed one at a time) as a GoPro-style MP4.

    ``fps`` exact (e.g. ``Fraction(30000, 1001)``); ``accl``/``gyro`` in the camera frame with
    times relative to the first frame; ``start_time_ns`` the first frame's time on the camera
    clock (ns since the Unix epoch); ``on_frame(n)`` is called after each frame with the number
    of frames written so far. Returns the final path. See the module docstring for the layout.
    """
    out_path = Path(path)
    fps = Fraction(fps)
    start_time_ns = _checked_args(fps, width, height, start_time_ns, telemetry, serial, accl, gyro)
    tmp = out_path.with_name(f".{out_path.name}.partial")
    try:
        tel = _Telemetry(fps, model, accl, gyro, readout_s) if telemetry else None
        container = av.open(
            str(tmp), mode="w", format="mp4", options={"write_tmcd": "1" if telemetry else "0"}
        )
        try:
            container.metadata["creation_time"] = _creation_time(start_time_ns)
            vs = container.add_stream("libx264", rate=fps)
            vs.width, vs.height, vs.pix_fmt = width, height, "yuv420p"
            if bitrate is None:
                vs.options = {"crf": str(crf), "preset": preset}
            else:  # a camera's constant bitrate: the encoder's rate control, with a camera-like buffer
                vs.bit_rate = int(bitrate)
                vs.options = {"preset": preset, "maxrate": str(int(bitrate)), "bufsize": str(int(bitrate))}
            ds = None
            if tel is not None:
                vs.metadata["handler_name"] = "GoPro AVC"
                vs.metadata["timecode"] = _timecode(start_time_ns, fps)
                ds = container.add_data_stream("bin_data")
                ds.metadata["handler_name"] = "GoPro MET"
                ds.time_base = Fraction(1, 1000)

            def mux_payload(k: int, n_known: int | None, last: bool) -> None:
                assert tel is not None and ds is not None
                data, pts, dur = tel.payload(k, n_known, last)
                pkt = av.Packet(data)
                pkt.stream = ds
                pkt.time_base = Fraction(1, 1000)
                pkt.pts = pkt.dts = pts
                pkt.duration = dur
                container.mux(pkt)

            n = 0
            time_base = 1 / fps
            for a in _frames_checked(frames, width, height):
                if tel is not None:
                    t_ns = tel.frame_time_ns(n)
                    while (tel.next_payload + 1) * tel.period_ms * 1_000_000 <= t_ns:
                        mux_payload(tel.next_payload, None, False)
                        tel.next_payload += 1
                vf = av.VideoFrame.from_ndarray(a, format="rgb24")
                vf.pts = n
                vf.time_base = time_base
                for pkt in vs.encode(vf):
                    container.mux(pkt)
                n += 1
                if on_frame is not None:
                    on_frame(n)
            if n == 0:
                raise ValueError("frames is empty: an MP4 needs at least one frame")
            for pkt in vs.encode(None):
                container.mux(pkt)
            if tel is not None:
                end_ns = tel.frame_time_ns(n)
                while True:
                    k = tel.next_payload
                    is_last = (k + 1) * tel.period_ms * 1_000_000 >= end_ns
                    mux_payload(k, n, is_last)
                    tel.next_payload += 1
                    if is_last:
                        break
        finally:
            container.close()
        if tel is not None and ds is not None:
            _add_udta_gpmf(tmp, ds.index, serial, model)
        _publish(tmp, out_path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return out_path
