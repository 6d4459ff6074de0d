"""Camera-calibration accuracy: the real ROS fisheye set against its reference (``ost.yaml``) and a
default-size virtual GoPro calibration video against its ground truth (intrinsics, IMU-to-camera
rotation, IMU time offset).

Usage: ``.venv/bin/python benchmarks/calibration_accuracy.py [--seeds N] [--duration S]``
(``../shared/real/`` is used when present). Targets (issue J): real set within 0.5 % focal and
1 px principal point; virtual within 0.3 % focal, 1 px principal point, 0.5 deg IMU rotation and
2 ms time offset.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from umi_ops.camera.calibrate import ChessboardSpec, calibrate_input

SHARED = Path(__file__).resolve().parents[2] / "shared"


def _line(name: str, fit: float, ref: float, unit: str) -> str:
    err = f"{100 * (fit / ref - 1):+.3f} %" if unit == "%" else f"{fit - ref:+.3f} px"
    return f"  {name}  fit {fit:10.3f}  reference {ref:10.3f}  error {err}"


def real_set(tmp: Path) -> None:
    import yaml

    folder = SHARED / "real" / "fisheye_calibration"
    if not folder.is_dir():
        print(f"real set: {folder} absent, skipped")
        return
    ref = yaml.safe_load((folder / "ost.yaml").read_text())
    K = ref["camera_matrix"]["data"]
    t0 = time.perf_counter()
    cal = calibrate_input(folder, ChessboardSpec(9, 7, 0.108), tmp / "real")
    i, r = cal.result.intrinsics, cal.result
    print(f"real set ({folder.name}, {r.n_detected} of {r.n_looked} images, {len(r.views)} views, "
          f"RMS {r.rms_px:.3f} px, coverage {100 * r.coverage:.0f} %, {time.perf_counter() - t0:.1f} s)")
    for name, fit, rv, unit in (("fx", i.fx, K[0], "%"), ("fy", i.fy, K[4], "%"), ("cx", i.cx, K[2], "px"),
                                ("cy", i.cy, K[5], "px")):
        print(_line(name, fit, rv, unit))
    print(f"  k  fit {np.round(i.k, 5).tolist()}  reference {ref['distortion_coefficients']['data']}")


def virtual(tmp: Path, seed: int, duration: float) -> dict[str, float]:
    from umi_ops.sim.calibration_video import CalibrationVideoConfig, record_calibration_video

    cfg = CalibrationVideoConfig(duration_s=duration, seed=seed)
    t0 = time.perf_counter()
    truth = record_calibration_video(tmp / f"virtual_{seed}.MP4", cfg)
    t_render = time.perf_counter() - t0
    cal = calibrate_input(truth.path, cfg.board, tmp / f"virtual_{seed}")
    t_cal = time.perf_counter() - t0 - t_render
    i, g, r = cal.result.intrinsics, truth.intrinsics, cal.result
    print(f"virtual seed {seed} ({cfg.width}x{cfg.height}, {duration:g} s, {r.n_detected} of {r.n_looked} frames, "
          f"{len(r.views)} views, RMS {r.rms_px:.3f} px, coverage {100 * r.coverage:.0f} %; "
          f"render {t_render:.1f} s, calibrate {t_cal:.1f} s)")
    for name, fit, rv, unit in (("fx", i.fx, g.fx, "%"), ("fy", i.fy, g.fy, "%"), ("cx", i.cx, g.cx, "px"),
                                ("cy", i.cy, g.cy, "px")):
        print(_line(name, fit, rv, unit))
    out = {
        "focal_pct": 100 * max(abs(i.fx / g.fx - 1), abs(i.fy / g.fy - 1)),
        "pp_px": max(abs(i.cx - g.cx), abs(i.cy - g.cy)),
    }
    al = cal.alignment
    if al is None:
        print(f"  IMU alignment: none ({cal.alignment_note})")
        return out
    rot = float(np.degrees(Rotation.from_matrix(truth.R_cam_imu.T @ al.R_cam_imu).magnitude()))
    dev = float(np.degrees(Rotation.from_matrix(truth.R_cam_imu_nominal.T @ truth.R_cam_imu).magnitude()))
    off = 1e3 * (al.time_offset_s - truth.time_offset_s)
    print(f"  IMU rotation error {rot:.3f} deg (true misalignment vs nominal axes {dev:.2f} deg, "
          f"fitted {al.deviation_deg:.2f} deg)")
    print(f"  IMU time offset fit {1e3 * al.time_offset_s:+.3f} ms, truth {1e3 * truth.time_offset_s:+.3f} ms, "
          f"error {off:+.3f} ms (residual {al.residual_rad_s:.3f} rad/s, {al.n_samples} pose pairs)")
    out.update(rot_deg=rot, offset_ms=abs(off))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=1, help="virtual videos to record (seeds 0..N-1)")
    ap.add_argument("--duration", type=float, default=12.0, help="seconds per virtual video")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="calib-bench-") as d:
        tmp = Path(d)
        real_set(tmp)
        rows = [virtual(tmp, s, args.duration) for s in range(args.seeds)]
    if len(rows) > 1:
        keys = sorted({k for r in rows for k in r})
        print("worst over seeds: " + ", ".join(f"{k} {max(r.get(k, np.nan) for r in rows):.3f}" for k in keys))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
