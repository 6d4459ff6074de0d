"""umi_ops.slam.gyro_check: self-calibration of focal/offset/axes on synthetic rotations; a real clip."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from umi_ops.slam.gyro_check import (
    GyroIntegrator,
    Lens,
    TrackPair,
    bearings,
    fit_axes,
    fit_focal,
    fit_time_offset,
    frame_quaternions,
    gpmf_settings,
    project,
    quat_wxyz,
    rotation_angle_deg,
    slope_cost,
    visual_rotvecs,
    window_agreement,
)

W, H, F_TRUE, FPS = 640, 360, 300.0, 30.0


def _synthetic(kind: str = "fisheye", noise_px: float = 0.3, seed: int = 0):
    """A camera rotating (pure rotation) in front of far points, its gyro, and tracked pairs."""
    rng = np.random.default_rng(seed)
    t_g = np.arange(0.0, 6.0, 1 / 200.0)
    w = np.stack(
        [0.6 * np.sin(2 * np.pi * 0.7 * t_g), 0.8 * np.sin(2 * np.pi * 0.4 * t_g + 1), 0.4 * np.cos(2 * np.pi * 1.1 * t_g)],
        axis=1,
    )
    gi = GyroIntegrator(t_g, w)
    pts_w = rng.normal(size=(3000, 3))
    pts_w /= np.linalg.norm(pts_w, axis=1, keepdims=True)
    lens = Lens(kind, F_TRUE, W / 2, H / 2)  # type: ignore[arg-type]
    t_f = np.arange(0.0, 5.5, 1 / FPS)
    rots = gi.at(t_f)
    pairs = []
    for i in range(len(t_f) - 1):
        b0 = rots[i].inv().apply(pts_w)
        b1 = rots[i + 1].inv().apply(pts_w)
        keep = (b0[:, 2] > 0.3) & (b1[:, 2] > 0.3)
        p0, p1 = project(b0[keep], lens), project(b1[keep], lens)
        inside = np.all((p0 >= 0) & (p0 < (W, H)) & (p1 >= 0) & (p1 < (W, H)), axis=1)
        p0 = p0[inside] + rng.normal(scale=noise_px, size=p0[inside].shape)
        p1 = p1[inside] + rng.normal(scale=noise_px, size=p1[inside].shape)
        pairs.append(TrackPair(i, i + 1, t_f[i], t_f[i + 1], p0[:300], p1[:300]))
    return gi, pairs


def test_bearings_roundtrip() -> None:
    for kind in ("pinhole", "fisheye"):
        lens = Lens(kind, 250.0, 320.0, 180.0)  # type: ignore[arg-type]
        p = np.array([[320.0, 180.0], [10.0, 20.0], [600.0, 350.0]])
        b = bearings(p, lens)
        assert np.allclose(np.linalg.norm(b, axis=1), 1.0)
        assert np.allclose(project(b, lens), p)


def test_self_calibration_recovers_focal_offset_axes() -> None:
    gi, pairs = _synthetic()
    t0 = np.array([p.t0 for p in pairs])
    t1 = np.array([p.t1 for p in pairs])
    dt = t1 - t0
    lens0 = Lens("fisheye", 200.0, W / 2, H / 2)
    rv0, ok0, masks = visual_rotvecs(pairs, lens0)
    assert ok0.all()

    # time offset: a gyro clock 40 ms ahead of the video is found
    shift = 0.04
    off, corr = fit_time_offset(rv0, dt, lambda o: gi.relative(t0 + o - shift, t1 + o - shift).as_rotvec())
    assert abs(off - shift) < 0.005 and corr > 0.95

    ref = gi.relative(t0, t1).as_rotvec()
    f, _ = fit_focal(pairs, masks, slope_cost(ok0, ref), lens0, (100.0, 1000.0))
    assert abs(f / F_TRUE - 1) < 0.03

    rv, ok, _ = visual_rotvecs(pairs, lens0.with_f(f))
    agr = window_agreement(pairs, rv, ok, ref)
    assert len(agr.err_deg) >= 8
    assert agr.median_deg < 0.2 and abs(agr.ratio - 1) < 0.03
    dev = rotation_angle_deg(Rotation.from_matrix(fit_axes(rv[ok], ref[ok])))[0]
    assert dev < 1.0

    # a wrong axis mapping (gyro x and z swapped) is seen as a large camera-from-gyro rotation
    swap = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    dev_bad = rotation_angle_deg(Rotation.from_matrix(fit_axes(rv[ok], ref[ok] @ swap.T)))[0]
    assert dev_bad > 80.0


def test_real_max_cori_matches_gyro(shared_dir: Path) -> None:
    """GoPro MAX: CORI⁻¹ frame-to-frame rotations agree with the reader's gyro in camera axes,
    and the file says HyperSmooth was on (so the video is stabilised and IORI is non-trivial)."""
    from umi_ops.gopro.reader import read_gopro

    path = shared_dir / "gopro" / "gpmf-parser" / "max-heromode.mp4"
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    s = gpmf_settings(path)
    assert s["EISE"] == "Y" and s["EISA"].startswith("HS")
    gf = read_gopro(path)
    assert gf.gyro is not None and gf.video is not None
    cq, iq = frame_quaternions(path, "CORI"), frame_quaternions(path, "IORI")
    assert cq is not None and iq is not None
    n = min(len(cq), gf.video.n_frames)
    t = np.arange(n) / float(gf.video.fps)
    cam = quat_wxyz(cq[:n]).inv()
    rc = (cam[:-1].inv() * cam[1:]).as_rotvec()
    gi = GyroIntegrator((gf.gyro.t_ns - (gf.start_t_ns or 0)) / 1e9, gf.gyro.xyz)
    rg = gi.relative(t[:-1], t[1:]).as_rotvec()
    dev = rotation_angle_deg(Rotation.from_matrix(fit_axes(rg, rc)))[0]
    assert dev < 10.0
    res = np.median(np.linalg.norm(rg - rc, axis=1))
    assert res < 0.4 * np.median(np.linalg.norm(rg, axis=1))
    assert np.degrees(np.median(np.linalg.norm(quat_wxyz(iq).as_rotvec(), axis=1))) > 0.5
