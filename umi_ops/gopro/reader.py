"""Read GoPro MP4 files (and bare GPMF payload files): camera facts, video facts, IMU.

Entry points: :func:`read_gopro` for ``.MP4``/``.MOV`` files, :func:`read_gpmf_payloads` for
``.raw``/``.gpmf`` files (``gpmd`` samples laid end to end), :func:`imu_table` for the
``imu`` table of docs/DESIGN.md section 5. Pure Python + numpy.

Time. Every time is int64 nanoseconds. ``GoProFile.start_t_ns`` is the time of the first
video frame on the camera clock, in ns since the Unix epoch: the date of ``mvhd``'s
creation time combined with the time of day of the ``tmcd`` timecode (the creation time
alone has 1-s resolution; the timecode has one frame; without a creation time the start is
unknown, None). GoPro cameras do not know their time
zone, so "UTC" here is whatever the camera clock was set to. IMU sample times ``t_ns`` are
on the same clock: ``start_t_ns`` plus the time since the first frame. Within a stream, the
samples of one payload are spread linearly between that payload's start and the next
payload's start. A payload's start is its ``STMP`` (microsecond time stamp of its first
sample) when the stream has one, aligned to the video by the ``STMP`` of the first payload of
a per-frame stream (``SHUT`` exposure times, whose first sample belongs to frame 0), as
GoPro's own parser does; otherwise it is the payload's MP4 time. The last payload of a file
is usually partial, so it is timed (and ``rate_hz`` computed) from the earlier payloads.
For payload files without an MP4 around them, ``t_ns`` counts from the first payload (0),
from ``STMP`` when present, else from the nominal 1.001 s payload spacing.

Axes. ``ImuStream.xyz_stored`` is the data in the file's stored channel order (after
``SCAL``); ``ImuStream.xyz`` is in the OpenCV camera frame (x right, y down, z forward) of
docs/DESIGN.md section 4: ``ORIN`` (or ``ORIO`` + ``MTRX``) names the GoPro body axis of every
stored channel, and :data:`R_CAM_GOPRO` turns GoPro body axes into camera axes (see the
derivation beside it). Files that write no ORIN (HERO5, early HERO6 firmware, Fusion) get
their model's documented order ("ZXY", "YxZ", "yXZ") and a warning. Accelerations in m/s²,
angular rates in rad/s.

The ``imu`` table. One row per gyroscope sample: when the accelerometer and the gyroscope run
at different rates (HERO5: gyroscope at twice the accelerometer rate) or on different time
stamps, the rows are on the gyroscope's time base and the accelerometer is linearly
interpolated onto it, per axis; gyroscope samples outside the accelerometer's time span are
dropped rather than extrapolated. When both share their time stamps (HERO6 and later) the
rows are the samples themselves, unchanged.
"""

from __future__ import annotations

import itertools
import os
import struct
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from umi_ops.gopro.klv import (
    KLV,
    STRUCTURAL_KEYS,
    KLVError,
    decode_numeric,
    decode_strings,
    iter_klv,
    parse_klv,
)
from umi_ops.gopro.mp4 import (
    MP4_EPOCH_OFFSET_S,
    Movie,
    Mp4Error,
    Track,
    read_movie,
    read_timecode,
    telemetry_payloads,
    telemetry_track,
)

__all__ = [
    "IMU_SCHEMA",
    "R_CAM_GOPRO",
    "GoProError",
    "GoProFile",
    "ImuStream",
    "StreamInfo",
    "VideoInfo",
    "camera_from_stored",
    "imu_table",
    "orin_matrix",
    "read_gopro",
    "read_gpmf_payloads",
]

NS_PER_S = 1_000_000_000

#: Rotation from the GoPro body frame to the OpenCV camera frame: ``v_cam = R_CAM_GOPRO @ v_gopro``.
#:
#: GoPro names its IMU axes X, Y, Z (``ORIN``/``ORIO`` letters): Z points up out of the top of
#: the camera, Y backwards out of the screen, X to the camera's left (right-handed; a camera
#: standing still on a table reads about +9.81 m/s² on Z, gpmf-parser issues #100 and #132).
#: In the OpenCV frame (x right, y down, z forward) that is X = -x, Y = -z, Z = -y.
#:
#: Check against UMI's measured IMU-from-camera rotation R ≈ [[-1,0,0],[0,0,-1],[0,-1,0]]
#: (ORB-SLAM3 ``Tbc`` of cheng-chi/ORB_SLAM3 ``gopro9_maxlens_fisheye_setting.yaml``, calibrated
#: with OpenICC): ``imu = R @ cam``. In which axis order are those ``imu`` samples?
#: - The JS gopro-telemetry library (what UMI runs to extract IMU JSON) reorders samples only
#:   when a stream has both ORIN and ORIO (``interpretKLV.js``: ``if ORIN && ORIO``) or MTRX.
#:   HERO9 (and HERO10/11) write ORIN "ZXY" alone, so gopro-telemetry outputs the *stored*
#:   order (Z, X, Y) for them.
#: - OpenICC, which produced that calibration, permutes gopro-telemetry's samples to
#:   (v[1], v[2], v[0]) = (X, Y, Z) before calibrating (``python/telemetry_converter.py``).
#:   So R is expressed in the GoPro body order X, Y, Z, not in the stored order.
#: - UMI's production ORB-SLAM3 setting (``gopro10_maxlens_fisheye_setting_v1_720.yaml``) says
#:   so itself: its ``IMU.T_b_c1`` is ``perm_mat @ open_cam_imu_tbc`` with
#:   perm_mat = [[0,0,1],[1,0,0],[0,1,0]] (X,Y,Z -> Z,X,Y), i.e. a rotation of about
#:   [[0,-1,0],[-1,0,0],[0,0,-1]] applied to the stored (gopro-telemetry) samples.
#: Hence R_gopro_cam = [[-1,0,0],[0,0,-1],[0,-1,0]] exactly (the signed axis map above), and for
#: HERO9's stored order R_stored_cam = orin_matrix("ZXY").T @ R_gopro_cam = [[0,-1,0],[-1,0,0],[0,0,-1]].
#: Reading R as if it applied to the stored order would instead give X = -z, Y = -y, Z = -x:
#: gravity on an upright camera would land on the camera's x axis, which contradicts UMI's own
#: HERO9 sample (../real/umi/hero9_imu_data.json: upright gripper, camera pitched down ~30°,
#: ACCL (8.33, -0.42, 4.94) m/s² in stored order; its GRAV stream, a gravity unit vector in the
#: camera frame, is (-0.045, 0.857, 0.504), which is -ACCL/|ACCL| mapped with this constant).
#: The tests keep both checks.
R_CAM_GOPRO: npt.NDArray[np.float64] = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, -1.0, 0.0]])

#: The ``imu`` table of docs/DESIGN.md section 5 (camera frame, m/s² and rad/s, t_ns on the camera clock).
IMU_SCHEMA = pa.schema(
    [
        pa.field("video_id", pa.string(), nullable=False),
        pa.field("t_ns", pa.int64(), nullable=False),
        pa.field("ax", pa.float64(), nullable=False),
        pa.field("ay", pa.float64(), nullable=False),
        pa.field("az", pa.float64(), nullable=False),
        pa.field("gx", pa.float64(), nullable=False),
        pa.field("gy", pa.float64(), nullable=False),
        pa.field("gz", pa.float64(), nullable=False),
    ]
)

#: GoPro's nominal payload spacing (one ``gpmd`` sample per 1.001 s).
NOMINAL_PAYLOAD_NS = 1_001_000_000
#: Streams whose first sample of a file belongs to the first video frame (used to align STMP).
_FRAME_STREAMS = ("SHUT", "ISOE", "ISOG", "CORI", "IORI")
_IMU_KEYS = ("ACCL", "GYRO")
#: Stored axis order of models that write no ORIN (gpmf-parser README per-model tables).
_DEFAULT_ORIN = (("HERO6", "YxZ"), ("FUSION", "yXZ"))
_FIRMWARE_MODELS = {
    "HD5": "HERO5 Black",
    "HD6": "HERO6 Black",
    "HD7": "HERO7 Black",
    "HD8": "HERO8 Black",
    "HD9": "HERO9 Black",
}
_CODECS = {
    "avc1": "h264",
    "avc3": "h264",
    "hvc1": "hevc",
    "hev1": "hevc",
    "mp4v": "mpeg4",
    "CFHD": "cineform",
}


class GoProError(ValueError):
    """A file that cannot be read as GoPro footage; the message names the file and the cause."""


@dataclass(frozen=True)
class VideoInfo:
    """The video track: ``fps`` exact (e.g. 30000/1001), ``n_frames``, size in pixels, codec name."""

    fps: Fraction
    n_frames: int
    width: int
    height: int
    codec: str


@dataclass(frozen=True)
class ImuStream:
    """One IMU stream (``name`` 'ACCL' or 'GYRO'), all N samples of the file.

    ``t_ns`` (N,) int64 on the camera clock; ``xyz`` (N, 3) float64 in the OpenCV camera frame;
    ``xyz_stored`` (N, 3) float64 in the file's stored channel order after SCAL; ``scal`` (3,)
    per-channel divisors; ``orin`` the stored axis order used (from the file, or the model
    default when the file has none); ``R_cam_stored`` (3, 3) with ``xyz = xyz_stored @ R.T``;
    ``unit`` as written (SIUN/UNIT); ``rate_hz`` measured, without the last payload."""

    name: str
    t_ns: npt.NDArray[np.int64]
    xyz: npt.NDArray[np.float64]
    xyz_stored: npt.NDArray[np.float64]
    scal: npt.NDArray[np.float64]
    orin: str
    unit: str
    rate_hz: float
    label: str = ""  # STNM
    orio: str | None = None
    mtrx: npt.NDArray[np.float64] | None = None  # (3, 3), out_orio = MTRX @ stored
    R_cam_stored: npt.NDArray[np.float64] = field(default_factory=lambda: np.eye(3))

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])


@dataclass(frozen=True)
class StreamInfo:
    """Summary of one telemetry stream (any FourCC): device, key, STNM, samples, rate."""

    device: str
    key: str
    name: str
    n_samples: int
    rate_hz: float | None
    unit: str | None = None


@dataclass
class GoProFile:
    """Everything :func:`read_gopro` learns about one file.

    ``start_t_ns``: first video frame on the camera clock, ns since the Unix epoch (None for
    payload files, or when the MP4 has no creation time; IMU ``t_ns`` then count from the first
    frame). ``creation_time_ns``: mvhd creation time (1-s resolution). ``timecode``:
    the tmcd label ("HH:MM:SS:FF") or None. ``warnings``: what was skipped or assumed."""

    path: Path
    model: str | None
    serial: str | None
    duration_s: float
    video: VideoInfo | None
    start_t_ns: int | None
    accl: ImuStream | None
    gyro: ImuStream | None
    streams: list[StreamInfo] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    firmware: str | None = None
    creation_time_ns: int | None = None
    timecode: str | None = None
    n_payloads: int = 0
    settings: dict[str, str] = field(default_factory=dict)  # SETTING_KEYS the file records (lens, stabilization)
    readout_s: float | None = None  # rolling-shutter readout (SROT, "Sensor read out time"); None: not recorded


# ------------------------------------------------------------------------------ axes


def orin_matrix(orin: str) -> npt.NDArray[np.float64]:
    """Signed permutation P (3, 3) with ``gopro_xyz = P @ stored`` for an ORIN string.

    Letter i of ORIN names the GoPro axis that stored channel i measures; uppercase means
    positive, lowercase negative ("zxY": channel 0 = -Z, channel 1 = -X, channel 2 = +Y)."""
    if len(orin) != 3 or sorted(orin.upper()) != ["X", "Y", "Z"]:
        raise ValueError(f"ORIN must name X, Y and Z once each, got {orin!r}")
    p = np.zeros((3, 3))
    for i, ch in enumerate(orin):
        p["XYZ".index(ch.upper()), i] = 1.0 if ch.isupper() else -1.0
    return p


def camera_from_stored(
    orin: str, orio: str | None = None, mtrx: npt.ArrayLike | None = None
) -> npt.NDArray[np.float64]:
    """Matrix M (3, 3) with ``v_cam = M @ v_stored`` (OpenCV camera frame).

    With ORIO and MTRX (HERO7/8, MAX) the matrix maps stored channels to the ORIO order
    (``out = MTRX @ stored``, row major, as gpmf-parser applies it); ORIO then names the axes.
    Otherwise ORIN names the axis of every stored channel."""
    if orio is not None and mtrx is not None:
        m = np.asarray(mtrx, dtype=np.float64).reshape(3, 3)
        return R_CAM_GOPRO @ orin_matrix(orio) @ m
    return R_CAM_GOPRO @ orin_matrix(orin)


# ------------------------------------------------------------------------------ payload parsing


@dataclass
class _Chunk:
    """One stream's data inside one payload."""

    payload: int
    device: str
    key: str
    n: int
    stnm: str = ""
    unit: str | None = None
    stmp_us: int | None = None
    tsmp: int | None = None
    scal: npt.NDArray[np.float64] | None = None
    orin: str | None = None
    orio: str | None = None
    mtrx: npt.NDArray[np.float64] | None = None
    raw: npt.NDArray[np.float64] | None = None  # (n, channels) before SCAL, IMU streams only


@dataclass
class _Payload:
    index: int
    start_ns: int | None  # movie time of the payload (MP4), None for payload files
    duration_ns: int | None
    devices: list[KLV]


def _first_str(klv: KLV | None) -> str | None:
    if klv is None:
        return None
    s = decode_strings(klv)
    return s[0].strip() if s else None


def _first_int(klv: KLV | None) -> int | None:
    if klv is None or not klv.value:
        return None
    return int(decode_numeric(klv).ravel()[0])


def _device_id(devc: KLV) -> str:
    """DVID as text: a number for telemetry devices, a FourCC ('HLMT') in udta settings."""
    k = devc.find("DVID")
    if k is None:
        return "?"
    if k.type_char in ("F", "c"):
        return _first_str(k) or "?"
    return str(_first_int(k))


def _stream_chunks(payload: int, devc: KLV) -> list[_Chunk]:
    device = _first_str(devc.find("DVNM")) or f"device {_device_id(devc)}"
    out: list[_Chunk] = []
    for strm in devc.find_all("STRM"):
        data = [c for c in strm.children if c.key not in STRUCTURAL_KEYS and not c.nested]
        if not data:
            continue
        key = data[-1].key
        records = [c for c in data if c.key == key]
        n = len(records) if len(records) > 1 else records[0].repeat
        unit = _first_str(strm.find("SIUN")) or _first_str(strm.find("UNIT"))
        ch = _Chunk(payload, device, key, n, _first_str(strm.find("STNM")) or "", unit)
        ch.stmp_us = _first_int(strm.find("STMP"))
        ch.tsmp = _first_int(strm.find("TSMP"))
        if key in _IMU_KEYS:
            rec = records[-1]
            arr = decode_numeric(rec).astype(np.float64)
            scal_klv = strm.find("SCAL")
            scal = decode_numeric(scal_klv).astype(np.float64).ravel() if scal_klv is not None else np.ones(1)
            if scal.size == 1:
                scal = np.repeat(scal, arr.shape[1])
            if scal.size != arr.shape[1] or np.any(scal == 0):
                raise KLVError(f"{device}/{key}: SCAL {scal.tolist()} does not fit {arr.shape[1]} channels")
            ch.raw, ch.scal, ch.n = arr, scal, arr.shape[0]
            ch.orin = _first_str(strm.find("ORIN"))
            ch.orio = _first_str(strm.find("ORIO"))
            m = strm.find("MTRX")
            if m is not None:
                mv = decode_numeric(m).astype(np.float64).ravel()
                ch.mtrx = mv.reshape(3, 3) if mv.size == 9 else None
        out.append(ch)
    return out


# ------------------------------------------------------------------------------ timing


def _frame_anchor(chunks: list[_Chunk], payloads: list[_Payload]) -> tuple[int, int] | None:
    """(stmp_us, movie_ns) of the first sample of a per-frame stream in the first payload."""
    if not chunks:
        return None
    first = min(c.payload for c in chunks)
    for key in _FRAME_STREAMS:
        for c in chunks:
            if c.payload == first and c.key == key and c.stmp_us is not None:
                p0 = payloads[first].start_ns
                return c.stmp_us, p0 if p0 is not None else 0
    return None


def _time_stream(
    chunks: list[_Chunk],
    payloads: list[_Payload],
    anchor: tuple[int, int] | None,
    label: str,
    warns: list[str],
) -> tuple[npt.NDArray[np.int64], float | None]:
    """Per-sample movie times (ns) of one stream's chunks (in payload order) and its rate."""
    if not chunks:
        return np.zeros(0, dtype=np.int64), None
    have_mp4 = all(payloads[c.payload].start_ns is not None for c in chunks)
    use_stmp = all(c.stmp_us is not None for c in chunks)
    if not use_stmp and any(c.stmp_us is not None for c in chunks):
        warns.append(f"{label}: STMP missing in some payloads; timed from payload times instead")
    starts: list[int] = []
    if use_stmp:
        if anchor is None:
            first = chunks[0]
            p0 = payloads[first.payload].start_ns
            anchor = (int(first.stmp_us or 0), p0 if p0 is not None else 0)
        a_us, a_ns = anchor
        starts = [a_ns + (int(c.stmp_us or 0) - a_us) * 1000 for c in chunks]
    elif have_mp4:
        starts = [int(payloads[c.payload].start_ns or 0) for c in chunks]
    else:
        p0 = chunks[0].payload
        starts = [(c.payload - p0) * NOMINAL_PAYLOAD_NS for c in chunks]
    # Each chunk ends where the chunk of the next (consecutive, readable) payload starts.
    ends: list[int | None] = []
    for i, c in enumerate(chunks):
        nxt = chunks[i + 1] if i + 1 < len(chunks) else None
        ends.append(starts[i + 1] if nxt is not None and nxt.payload == c.payload + 1 else None)
    span = sum((e - s) for s, e in zip(starts, ends, strict=True) if e is not None and e > s)
    count = sum(c.n for c, e, s in zip(chunks, ends, starts, strict=True) if e is not None and e > s)
    # Across a skipped payload TSMP still tells how many samples lie between two starts.
    for i, (a, b) in enumerate(itertools.pairwise(chunks)):
        if ends[i] is None and a.tsmp is not None and b.tsmp is not None and starts[i + 1] > starts[i]:
            between = (b.tsmp - b.n) - (a.tsmp - a.n)
            if between >= a.n:
                span += starts[i + 1] - starts[i]
                count += between
    rate: float | None = None
    if span > 0 and count > 0:
        rate = count * NS_PER_S / span
    else:
        dur = [payloads[c.payload].duration_ns for c in chunks]
        tot = sum(d for d in dur if d)
        if tot:
            rate = sum(c.n for c in chunks) * NS_PER_S / tot
        elif not have_mp4:
            rate = sum(c.n for c in chunks) * NS_PER_S / (len(chunks) * NOMINAL_PAYLOAD_NS)
    if any(s2 <= s1 for s1, s2 in itertools.pairwise(starts)):
        warns.append(f"{label}: payload start times are not increasing")
    parts: list[npt.NDArray[np.int64]] = []
    for c, s, e in zip(chunks, starts, ends, strict=True):
        if c.n == 0:
            continue
        idx = np.arange(c.n, dtype=np.float64)
        if e is not None and e > s:
            step = (e - s) / c.n
        elif rate:
            step = NS_PER_S / rate
        else:
            step = 0.0
        parts.append(s + np.round(idx * step).astype(np.int64))
    t = np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)
    # TSMP counts samples delivered so far; a jump larger than the payload means data was lost.
    lost = 0
    for a, b in itertools.pairwise(chunks):
        if a.tsmp is not None and b.tsmp is not None and b.payload == a.payload + 1:
            lost += max(0, (b.tsmp - a.tsmp) - b.n)
    if lost:
        warns.append(f"{label}: TSMP says {lost} samples were not stored")
    return t.astype(np.int64), rate


# ------------------------------------------------------------------------------ assembling


def _model_default_orin(model: str | None) -> str:
    up = (model or "").upper()
    for name, orin in _DEFAULT_ORIN:
        if name in up:
            return orin
    return "ZXY"


def _imu_stream(
    chunks: list[_Chunk],
    t_movie: npt.NDArray[np.int64],
    rate: float | None,
    t0_ns: int,
    model: str | None,
    warns: list[str],
) -> ImuStream | None:
    good = [c for c in chunks if c.raw is not None and c.raw.shape[1] == 3]
    if len(good) != len(chunks):
        warns.append(f"{chunks[0].device}/{chunks[0].key}: samples without 3 axes skipped")
    if not good or len(good) != len(chunks):
        return None
    last = good[-1]
    orin, orio, mtrx = last.orin, last.orio, last.mtrx
    key = last.key
    if orin is None:
        orin = _model_default_orin(model)
        warns.append(f"{key} has no ORIN; assumed {orin!r} (stored order of {model or 'HERO5'})")
    try:
        m_cam = camera_from_stored(orin, orio, mtrx if orio is not None else None)
    except ValueError as e:
        warns.append(f"{key}: bad axis metadata ({e}); assumed 'ZXY'")
        orin, orio, mtrx = "ZXY", None, None
        m_cam = camera_from_stored(orin)
    if orio is not None and mtrx is not None:
        perm = orin_matrix(orio).T @ orin_matrix(orin)  # stored -> ORIO order implied by ORIN
        if np.all(np.isin(mtrx, (-1.0, 0.0, 1.0))) and not np.array_equal(perm, mtrx):
            warns.append(f"{key}: MTRX disagrees with ORIN {orin!r} -> ORIO {orio!r}; MTRX used")
    if any(c.orin != last.orin or c.orio != last.orio for c in good):
        warns.append(f"{key}: axis order changes within the file; the last one is used")
    stored = np.concatenate([c.raw / c.scal for c in good if c.raw is not None and c.scal is not None])
    return ImuStream(
        name=key,
        t_ns=(t_movie + t0_ns).astype(np.int64),
        xyz=stored @ m_cam.T,
        xyz_stored=stored,
        scal=last.scal if last.scal is not None else np.ones(3),
        orin=orin,
        unit=last.unit or "",
        rate_hz=float(rate) if rate else float("nan"),
        label=last.stnm,
        orio=orio,
        mtrx=mtrx,
        R_cam_stored=m_cam,
    )


@dataclass
class _Telemetry:
    accl: ImuStream | None
    gyro: ImuStream | None
    streams: list[StreamInfo]
    dvnm: str | None
    span_ns: int


def _assemble(payloads: list[_Payload], t0_ns: int, model: str | None, warns: list[str]) -> _Telemetry:
    chunks: list[_Chunk] = []
    for p in payloads:
        for d in p.devices:
            if d.key != "DEVC":
                continue
            try:
                chunks.extend(_stream_chunks(p.index, d))
            except (KLVError, ValueError) as e:
                warns.append(f"payload {p.index}: stream data unreadable ({e}); skipped")
    anchor = _frame_anchor(chunks, payloads)
    groups: dict[tuple[str, str], list[_Chunk]] = {}
    for c in chunks:
        groups.setdefault((c.device, c.key), []).append(c)
    streams: list[StreamInfo] = []
    imu: dict[str, ImuStream | None] = {}
    dvnm: str | None = None
    span = 0
    for (device, key), cs in groups.items():
        cs.sort(key=lambda c: c.payload)
        t, rate = _time_stream(cs, payloads, anchor, f"{device}/{key}", warns)
        if len(t):
            span = max(span, int(t[-1]))
        streams.append(StreamInfo(device, key, cs[-1].stnm, sum(c.n for c in cs), rate, cs[-1].unit))
        if key in _IMU_KEYS and key not in imu:
            dvnm = dvnm or device
            imu[key] = _imu_stream(cs, t, rate, t0_ns, model or device, warns)
    return _Telemetry(imu.get("ACCL"), imu.get("GYRO"), streams, dvnm, span)


def _readout_s(payloads: list[_Payload]) -> float | None:
    """The sensor's readout time (s) from the first SROT sample (ms, HERO7 and later), None without one."""
    for p in payloads:
        for d in p.devices:
            for k in d.walk():
                if k.key == "SROT" and not k.nested:
                    try:
                        v = np.asarray(decode_numeric(k), dtype=np.float64).ravel()
                    except (KLVError, ValueError):
                        continue
                    if len(v) and np.isfinite(v[0]) and 0 < v[0] < 1000:
                        return float(v[0]) / 1e3
    return None


def _generic_device_name(name: str | None) -> bool:
    return not name or name.lower() in ("camera", "global settings", "video global settings")


#: The text settings read from a file's ``moov/udta/GPMF`` (and payloads): serial, model, firmware, and the
#: recording settings a preflight checks (``VFOV`` lens / field of view, ``EISE`` stabilization on "Y"/"N",
#: ``EISA`` which stabilization, e.g. "HS EIS" for HyperSmooth).
SETTING_KEYS = ("CASN", "MINF", "FMWR", "VFOV", "EISE", "EISA")


def _settings_from_klv(klvs: list[KLV]) -> dict[str, str]:
    """The :data:`SETTING_KEYS` found anywhere in a KLV tree (the first of each)."""
    found: dict[str, str] = {}
    for top in klvs:
        for k in top.walk():
            if k.key in SETTING_KEYS and k.key not in found and k.type_char in ("c", "u"):
                v = _first_str(k)
                if v:
                    found[k.key] = v
    return found


def _pick_model(settings: dict[str, str], dvnm: str | None, firmware: str | None) -> str | None:
    if settings.get("MINF"):
        return settings["MINF"]
    if not _generic_device_name(dvnm):
        return dvnm
    if firmware:
        return _FIRMWARE_MODELS.get(firmware[:3].upper())
    return None


# ------------------------------------------------------------------------------ MP4 files


def _video_info(t: Track) -> VideoInfo:
    n = len(t.samples)
    d = t.samples.durations
    if n and t.timescale and np.all(d == d[0]) and d[0] > 0:
        fps = Fraction(t.timescale, int(d[0]))
    elif n and t.timescale and int(d.sum()) > 0:
        fps = Fraction(n * t.timescale, int(d.sum())).limit_denominator(1001 * 1000)
    else:
        fps = Fraction(0)
    fmt = t.sample_format or "?"
    return VideoInfo(fps, n, t.width, t.height, _CODECS.get(fmt, fmt))


def _start_time_ns(movie: Movie, warns: list[str]) -> tuple[int | None, int | None, str | None]:
    """(start_t_ns, creation_time_ns, timecode label)."""
    creation_ns = None
    if movie.creation_time_1904:
        creation_ns = (movie.creation_time_1904 - MP4_EPOCH_OFFSET_S) * NS_PER_S
    try:
        tc = read_timecode(movie)
    except (Mp4Error, struct.error) as e:
        warns.append(f"timecode unreadable ({e}); start time from the creation time")
        tc = None
    if tc is None:
        if creation_ns is None:
            warns.append("no creation time and no timecode: start time unknown")
        return creation_ns, creation_ns, None
    if creation_ns is None:
        warns.append(
            f"no creation time (mvhd): start time unknown (timecode {tc} gives only the time of day)"
        )
        return None, None, str(tc)
    tod = tc.seconds_of_day_ns()
    day = NS_PER_S * 86_400
    midnight = creation_ns - creation_ns % day
    start = min((midnight + k * day + tod for k in (-1, 0, 1)), key=lambda s: abs(s - creation_ns))
    return start, creation_ns, str(tc)


def read_gopro(path: str | os.PathLike[str]) -> GoProFile:
    """Read a GoPro MP4: camera facts, video facts, start time, IMU streams, stream summary.

    Raises :class:`GoProError` (message names the file and the cause) for a missing, empty,
    non-MP4, truncated or telemetry-less file. A corrupted payload in the middle is skipped
    and reported in ``warnings``."""
    p = Path(path)
    warns: list[str] = []
    try:
        movie = read_movie(p)
    except FileNotFoundError as e:
        raise GoProError(f"{p}: file not found") from e
    except OSError as e:
        raise GoProError(f"{p}: cannot read ({e.strerror or e})") from e
    except Mp4Error as e:
        raise GoProError(f"{p}: {e}") from e
    track = telemetry_track(movie)
    if track is None:
        raise GoProError(
            f"{p}: no GPMF telemetry track (no 'meta' track with 'gpmd' samples): not a GoPro "
            "recording, or the telemetry was dropped by a re-encode/remux"
        )
    settings: dict[str, str] = {}
    if "GPMF" in movie.udta:
        try:
            settings = _settings_from_klv(parse_klv(movie.udta["GPMF"]))
        except KLVError as e:
            warns.append(f"moov/udta/GPMF unreadable ({e}); no serial/model from it")
    firmware = settings.get("FMWR")
    if firmware is None and "FIRM" in movie.udta:
        firmware = movie.udta["FIRM"].split(b"\x00", 1)[0].decode("latin-1").strip() or None
    video_track = next((t for t in movie.tracks if t.handler_type == "vide" and len(t.samples)), None)
    video = _video_info(video_track) if video_track is not None else None
    start_t_ns, creation_ns, tc_label = _start_time_ns(movie, warns)

    payloads: list[_Payload] = []
    try:
        for tp in telemetry_payloads(movie):
            try:
                devices = parse_klv(tp.data)
                if not devices or devices[0].key != "DEVC":
                    raise KLVError("payload does not start with DEVC")
            except KLVError as e:
                warns.append(f"payload {tp.index} (t={tp.time_ns / NS_PER_S:.3f} s) corrupted ({e}); skipped")
                devices = []
            payloads.append(_Payload(tp.index, tp.time_ns, tp.duration_ns, devices))
    except Mp4Error as e:
        raise GoProError(f"{p}: {e}") from e
    if payloads and all(not pl.devices for pl in payloads):
        raise GoProError(f"{p}: every telemetry payload is corrupted ({warns[-1] if warns else ''})")
    tel = _assemble(payloads, start_t_ns or 0, _pick_model(settings, None, firmware), warns)
    model = _pick_model(settings, tel.dvnm, firmware)
    duration_s = movie.duration / movie.timescale if movie.timescale else 0.0
    return GoProFile(
        path=p,
        model=model,
        serial=settings.get("CASN"),
        duration_s=duration_s,
        video=video,
        start_t_ns=start_t_ns,
        accl=tel.accl,
        gyro=tel.gyro,
        streams=tel.streams,
        warnings=warns,
        firmware=firmware,
        creation_time_ns=creation_ns,
        timecode=tc_label,
        n_payloads=len(payloads),
        settings=settings,
        readout_s=_readout_s(payloads),
    )


# ------------------------------------------------------------------------------ payload files


def _split_payloads(klvs: list[KLV]) -> list[list[KLV]]:
    """Group top-level DEVCs into payloads: a payload ends when a device id repeats."""
    out: list[list[KLV]] = []
    seen: set[str] = set()
    for k in klvs:
        dev = f"{_device_id(k)}/{_first_str(k.find('DVNM'))}" if k.nested else k.key
        if not out or dev in seen:
            out.append([])
            seen = set()
        out[-1].append(k)
        seen.add(dev)
    return out


def read_gpmf_payloads(path: str | os.PathLike[str]) -> GoProFile:
    """Read a ``.raw``/``.gpmf`` file of GPMF payloads laid end to end (no MP4 around them).

    Same result as :func:`read_gopro` minus the video facts: ``video`` and ``start_t_ns`` are
    None and ``t_ns`` counts from the first payload. Serial/model come from CASN/MINF when the
    file holds them (a ``udta/GPMF`` body), else the model from DVNM."""
    p = Path(path)
    warns: list[str] = []
    try:
        data = p.read_bytes()
    except FileNotFoundError as e:
        raise GoProError(f"{p}: file not found") from e
    except OSError as e:
        raise GoProError(f"{p}: cannot read ({e.strerror or e})") from e
    if not data:
        raise GoProError(f"{p}: empty file (0 bytes)")
    try:
        klvs = parse_klv(data)
    except KLVError as e:
        # Keep what precedes the damage: re-parse up to the last good record.
        good: list[KLV] = []
        records = iter_klv(data)
        while True:
            try:
                good.append(next(records))
            except (KLVError, StopIteration):
                break
        if not good:
            raise GoProError(f"{p}: not GPMF data ({e})") from e
        warns.append(f"GPMF data corrupted after byte {good[-1].offset} ({e}); the rest is skipped")
        klvs = good
    if not klvs or klvs[0].key != "DEVC":
        raise GoProError(
            f"{p}: not GPMF data (first record is {klvs[0].key if klvs else 'missing'}, not DEVC)"
        )
    settings = _settings_from_klv(klvs)
    groups = _split_payloads(klvs)
    payloads = [_Payload(i, None, None, g) for i, g in enumerate(groups)]
    tel = _assemble(payloads, 0, settings.get("MINF"), warns)
    if tel.accl is None and tel.gyro is None and not settings and not tel.streams:
        raise GoProError(f"{p}: GPMF data without any stream")
    model = _pick_model(settings, tel.dvnm, settings.get("FMWR"))
    span_s = max(
        tel.span_ns / NS_PER_S, len(payloads) * NOMINAL_PAYLOAD_NS / NS_PER_S if tel.streams else 0.0
    )
    return GoProFile(
        path=p,
        model=model,
        serial=settings.get("CASN"),
        duration_s=span_s,
        video=None,
        start_t_ns=None,
        accl=tel.accl,
        gyro=tel.gyro,
        streams=tel.streams,
        warnings=warns,
        firmware=settings.get("FMWR"),
        n_payloads=len(payloads),
        settings=settings,
    )


def read_any(path: str | os.PathLike[str]) -> GoProFile:
    """:func:`read_gpmf_payloads` for ``.raw``/``.gpmf``/``.bin`` names, else :func:`read_gopro`."""
    if Path(path).suffix.lower() in (".raw", ".gpmf", ".bin"):
        return read_gpmf_payloads(path)
    return read_gopro(path)


# ------------------------------------------------------------------------------ imu table


def imu_table(gopro_file: GoProFile, video_id: str) -> pa.Table:
    """The ``imu`` table (:data:`IMU_SCHEMA`) of one file: one row per gyroscope sample.

    Camera frame, m/s² (ax, ay, az) and rad/s (gx, gy, gz), ``t_ns`` on the camera clock. When
    the accelerometer has other time stamps than the gyroscope (e.g. HERO5, half the rate), it
    is linearly interpolated onto the gyroscope's times and gyroscope samples outside the
    accelerometer's span are dropped. Raises :class:`GoProError` without both streams."""
    a, g = gopro_file.accl, gopro_file.gyro
    if a is None or g is None or not len(a) or not len(g):
        missing = " and ".join(n for n, s in (("ACCL", a), ("GYRO", g)) if s is None or not len(s))
        raise GoProError(f"{gopro_file.path}: no {missing} samples, cannot build the imu table")
    if len(a) == len(g) and np.array_equal(a.t_ns, g.t_ns):
        t, acc, gyr = g.t_ns, a.xyz, g.xyz
    else:
        if np.any(np.diff(a.t_ns) < 0):
            raise GoProError(f"{gopro_file.path}: accelerometer times are not sorted")
        keep = (g.t_ns >= a.t_ns[0]) & (g.t_ns <= a.t_ns[-1])
        t, gyr = g.t_ns[keep], g.xyz[keep]
        ta = (a.t_ns - a.t_ns[0]).astype(np.float64)
        tq = (t - a.t_ns[0]).astype(np.float64)
        acc = np.stack([np.interp(tq, ta, a.xyz[:, i]) for i in range(3)], axis=1)
    n = int(t.shape[0])
    return pa.table(
        {
            "video_id": pa.array([video_id] * n, pa.string()),
            "t_ns": pa.array(t, pa.int64()),
            "ax": acc[:, 0],
            "ay": acc[:, 1],
            "az": acc[:, 2],
            "gx": gyr[:, 0],
            "gy": gyr[:, 1],
            "gz": gyr[:, 2],
        },
        schema=IMU_SCHEMA,
    )
