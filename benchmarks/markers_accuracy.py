"""Marker-stage accuracy on a virtual session: width MAE / p95, finger-tag detection rate, table tag error.

Usage: ``.venv/bin/python benchmarks/markers_accuracy.py [scene_dir]`` (default
``$UMI_DATA/sessions/demo_cup``; ``UMI_DATA`` defaults to ``umi_data`` in the repository, made by
``make demo``). Targets (issue C): width MAE <= 1.5 mm, p95 <= 4 mm, detection rate >= 98 %,
table tag position error <= 5 mm at 0.3-1 m.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from umi_ops.markers.evaluate import evaluate_scene


def main() -> int:
    root = Path(os.environ.get("UMI_DATA", Path(__file__).resolve().parents[1] / "umi_data"))
    scene_dir = Path(sys.argv[1]) if len(sys.argv) > 1 else root / "sessions" / "demo_cup"
    if not (scene_dir / "ground_truth" / "session.json").exists():
        print(f"{scene_dir}: no virtual session there (run `make demo` first)", file=sys.stderr)
        return 1
    t0 = time.perf_counter()
    r = evaluate_scene(scene_dir)
    for c in r["calibrations"]:
        print(f"gripper {c.gripper_id} ({c.camera_serial}): status {c.status} offset {c.offset} "
              f"max_width {c.max_width} n_frames {c.n_frames} {c.reason or ''}")
    print(f"scene {r['scene']}: width MAE {r['width_mae_mm']:.2f} mm, p95 {r['width_p95_mm']:.2f} mm "
          f"over {r['width_frames']} demo frames")
    print(f"finger tag detection rate {100 * r['detection_rate']:.2f} % of {r['demo_frames']} demo frames")
    print(f"one finger tag only: width MAE {r['single_tag_mae_mm']:.2f} mm, p95 {r['single_tag_p95_mm']:.2f} mm over "
          f"{r['single_tag_frames']} demo frames; a width from two or one tag in {100 * r['width_known_rate']:.2f} %")
    print(f"table tag position error at 0.3-1 m: mean {r['table_err_mean_mm']:.2f} mm, median "
          f"{r['table_err_median_mm']:.2f} mm, p95 {r['table_err_p95_mm']:.2f} mm over {r['table_detections']} detections")
    print(f"({time.perf_counter() - t0:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
