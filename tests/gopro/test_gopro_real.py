"""Real GoPro samples from ../shared/gopro decode with plausible physics (skipped when absent)."""

from __future__ import annotations

import datetime as dt
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from umi_ops.gopro.klv import decode_numeric, parse_klv
from umi_ops.gopro.mp4 import read_movie, read_sample, telemetry_track
from umi_ops.gopro.reader import GoProFile, imu_table, read_any, read_gopro, read_gpmf_payloads

G = 9.81
PAYLOAD_FILES = [
    "gpmf-parser/hero5.raw",
    "gpmf-parser/hero6.raw",
    "gpmf-parser/hero6+ble.raw",
    "gpmf-parser/Fusion.raw",
    "gpmf-parser/karma.raw",
    "gopro-telemetry/hero7.raw",
    "gopro-telemetry/hero11.raw",
    "gopro-telemetry/consecutive1.raw",
    "gopro-telemetry/consecutive2.raw",
    "dustin-gpmf/walking.gpmf",
    "dustin-gpmf/grass.gpmf",
    "dustin-gpmf/basement.gpmf",
    "dustin-gpmf/hero6.gpmf",
]


def _imu(g: GoProFile) -> tuple[np.ndarray, np.ndarray]:
    t = imu_table(g, "x")
    acc = np.stack([t.column(c).to_numpy() for c in ("ax", "ay", "az")], axis=1)
    gyr = np.stack([t.column(c).to_numpy() for c in ("gx", "gy", "gz")], axis=1)
    return acc, gyr


def _still_gravity(g: GoProFile) -> tuple[float, float]:
    """(fraction of still samples, median |accel| over them): still = 0.25-s mean |gyro| < 0.1 rad/s."""
    acc, gyr = _imu(g)
    assert g.gyro is not None
    n = max(10, round(0.25 * g.gyro.rate_hz))
    k = np.ones(n) / n
    w = np.convolve(np.linalg.norm(gyr, axis=1), k, "same")
    a = np.convolve(np.linalg.norm(acc, axis=1), k, "same")
    still = w < 0.1
    return float(still.mean()), float(np.median(a[still])) if still.any() else float("nan")


def _grav(path: Path) -> np.ndarray:
    """Mean of the GRAV stream (a gravity unit vector GoPro writes in the camera frame)."""
    if path.suffix.lower() == ".mp4":
        m = read_movie(path)
        t = telemetry_track(m)
        assert t is not None
        with open(path, "rb") as f:
            klvs = [k for i in range(len(t.samples)) for k in parse_klv(read_sample(f, t.samples, i))]
    else:
        klvs = parse_klv(path.read_bytes())
    vals = []
    for d in klvs:
        for s in d.find_all("STRM"):
            g, sc = s.find("GRAV"), s.find("SCAL")
            if g is not None and sc is not None:
                vals.append(decode_numeric(g) / decode_numeric(sc).ravel()[0])
    v = np.concatenate(vals).mean(axis=0)
    return v / np.linalg.norm(v)


def test_karma_hero5(real_file) -> None:
    g = read_gopro(real_file("gpmf-parser/karma.mp4"))
    assert g.serial is None  # HERO5 writes no CASN
    assert g.model == "HERO5 Black"
    assert g.video is not None
    assert (g.video.fps, g.video.n_frames, g.video.width, g.video.height) == (
        Fraction(30000, 1001),
        362,
        854,
        480,
    )
    assert g.timecode == "19:26:48:04"
    day = int(dt.datetime(2017, 4, 17, tzinfo=dt.UTC).timestamp()) * 1_000_000_000
    assert (
        g.start_t_ns == day + (19 * 3600 + 26 * 60 + 48) * 1_000_000_000 + 4 * 3003 * 1_000_000_000 // 90000
    )
    assert g.accl is not None and g.gyro is not None
    assert g.accl.orin == "ZXY" and any("no ORIN" in w for w in g.warnings)
    assert 190 < g.accl.rate_hz < 210
    assert 380 < g.gyro.rate_hz < 420
    assert g.gyro.rate_hz / g.accl.rate_hz == pytest.approx(2.0, abs=0.05)
    frac, a = _still_gravity(g)
    assert frac > 0.5 and a == pytest.approx(G, abs=0.6)
    acc, _ = _imu(g)
    assert acc.mean(axis=0)[1] < -9.0  # camera upright: specific force points up, -y
    t = imu_table(g, "karma")
    assert t.num_rows > 0.99 * len(g.gyro)  # gyro time base, accel interpolated
    assert g.accl.t_ns[0] >= g.start_t_ns and g.accl.t_ns[-1] < g.start_t_ns + 13_000_000_000
    assert any(s.device != "Camera" for s in g.streams)  # the Karma drone is a second device


def test_hero7_orin_orio_mtrx(real_file) -> None:
    g = read_gopro(real_file("gpmf-parser/hero7_e27b702.mp4"))
    assert (g.model, g.serial) == ("HERO7 Black", "C3281324500963")
    assert g.accl is not None and g.gyro is not None
    assert (g.accl.orin, g.accl.orio) == ("YxZ", "ZXY") and g.accl.mtrx is not None
    assert 190 < g.accl.rate_hz < 210 and 190 < g.gyro.rate_hz < 210
    acc, _ = _imu(g)
    assert 9.3 < np.median(np.linalg.norm(acc, axis=1)) < 11.2  # HERO7 IMUs are not factory-calibrated
    assert acc.mean(axis=0)[1] < -8.0
    assert g.start_t_ns is not None and g.timecode == "11:12:47:22"


def test_max_xzy_with_mtrx(real_file) -> None:
    p = real_file("gpmf-parser/max-heromode.mp4")
    g = read_gopro(p)
    assert (g.model, g.serial) == ("GoPro Max", "C3353424500199")
    assert g.accl is not None and g.gyro is not None
    assert (g.accl.orin, g.accl.orio) == ("XzY", "ZXY")
    assert g.accl.mtrx is not None and not np.allclose(g.accl.mtrx, g.accl.mtrx.T)
    assert 190 < g.accl.rate_hz < 210
    acc, _ = _imu(g)
    down = -acc.mean(axis=0) / np.linalg.norm(acc.mean(axis=0))
    assert down @ _grav(p) > 0.999
    assert abs(g.accl.t_ns[0] - g.start_t_ns) < 20_000_000  # aligned to frame 0 through SHUT's STMP


def test_max_mtrx_convention_matches_gpmf_parser(real_file) -> None:
    pgfp = pytest.importorskip("py_gpmf_parser")
    p = real_file("gpmf-parser/max-heromode.mp4")
    g = read_gopro(p)
    assert g.accl is not None and g.accl.mtrx is not None
    ex = pgfp.GoProTelemetryExtractor(str(p))
    ex.open_source()
    try:
        data, _ = ex.extract_data("ACCL")  # gpmf-parser applies MTRX: output in ORIO order
    finally:
        ex.close()
    assert np.abs(data - g.accl.xyz_stored @ g.accl.mtrx.T).max() < 1e-6


@pytest.mark.parametrize(
    "rel", ["dustin-gpmf/walking.gpmf", "dustin-gpmf/grass.gpmf", "dustin-gpmf/basement.gpmf"]
)
def test_hero8_payload_files(real_file, rel: str) -> None:
    g = read_gpmf_payloads(real_file(rel))
    assert g.model == "HERO8 Black" and g.video is None and g.start_t_ns is None
    assert g.accl is not None and g.gyro is not None
    assert g.accl.orin == "zxY" and g.accl.orio == "ZXY"
    assert 195 < g.accl.rate_hz < 210 and 195 < g.gyro.rate_hz < 210
    assert np.all(np.diff(g.gyro.t_ns) > 0)


@pytest.mark.parametrize(
    "rel",
    [
        "gpmf-parser/karma.mp4",
        "gpmf-parser/karma.raw",
        "gpmf-parser/hero6+ble.raw",
        "gopro-telemetry/hero11.raw",
        "dustin-gpmf/basement.gpmf",
    ],
)
def test_gravity_when_still(real_file, rel: str) -> None:
    g = read_any(real_file(rel))
    frac, a = _still_gravity(g)
    assert frac > 0.5
    assert a == pytest.approx(G, abs=0.6)


def test_hero11_gravity_direction_matches_grav(real_file) -> None:
    p = real_file("gopro-telemetry/hero11.raw")
    g = read_gpmf_payloads(p)
    assert g.model == "HERO11 Black" and g.accl is not None and g.accl.orin == "ZXY"
    acc, _ = _imu(g)
    down = -acc.mean(axis=0) / np.linalg.norm(acc.mean(axis=0))
    assert down @ _grav(p) > 0.999


@pytest.mark.parametrize("rel", PAYLOAD_FILES)
def test_payload_files_decode(real_file, rel: str) -> None:
    g = read_gpmf_payloads(real_file(rel))
    assert g.accl is not None and g.gyro is not None
    assert len(g.accl) > 150 and len(g.gyro) >= len(g.accl) - 1
    assert g.accl.unit == "m/s²" and g.gyro.unit == "rad/s"
    assert 8.5 < np.median(np.linalg.norm(g.accl.xyz, axis=1)) < 11.5
    assert 150 < g.accl.rate_hz < 240
    assert g.n_payloads >= 1 and g.duration_s > 0.9


def test_mp4_header_payload_holds_serial_and_model(real_file) -> None:
    g = read_gpmf_payloads(real_file("gopro-telemetry/mp4header.raw"))
    assert (g.model, g.serial) == ("HERO7 Black", "C3281325934846")
    assert g.accl is None
