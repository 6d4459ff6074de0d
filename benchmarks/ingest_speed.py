"""Ingest speed and memory: seconds of ingest per minute of video, and peak memory versus video length.

    .venv/bin/python benchmarks/ingest_speed.py              # the default session ($UMI_DATA/sessions/demo_cup)
    .venv/bin/python benchmarks/ingest_speed.py --scene DIR  # any scene folder

Memory: one short and one long synthetic HERO9-style video (same content rate) are ingested
in separate processes, side by side; streaming means their peak RSS is about the same.
Prints figures only (these machines are shared and noisy).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from fractions import Fraction
from pathlib import Path

import numpy as np

_CHILD = """
import json, resource, sys, time
from pathlib import Path
from umi_ops.ingest.registry import scan_raw_videos
from umi_ops.ingest.videos import ingest_scene
scene = Path(sys.argv[1])
t = time.perf_counter()
res = ingest_scene(scene, scan_raw_videos(scene))
dt = time.perf_counter() - t
print(json.dumps({"seconds": dt, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "video_s": sum(res.videos.column("duration_s").to_pylist()),
                  "statuses": sorted(set(res.videos.column("status").to_pylist()))}))
"""


def _run_child(scene: Path) -> dict[str, float]:
    out = subprocess.run([sys.executable, "-c", _CHILD, str(scene)], check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _synthetic_scene(root: Path, name: str, seconds: float) -> Path:
    from umi_ops.gopro.writer import ImuSeries, write_gopro_mp4

    fps = Fraction(30000, 1001)
    n = int(seconds * float(fps))
    yy, xx = np.mgrid[0:480, 0:640]

    def frames():
        for k in range(n):
            img = ((xx + 3 * k) % 256).astype(np.uint8)
            yield np.stack([img, ((yy + k) % 256).astype(np.uint8), img[::-1]], axis=2)

    t = np.arange(int(seconds * 200)) * 5_000_000
    acc = np.tile([0.0, -9.81, 0.0], (len(t), 1))
    scene = root / name
    (scene / "raw_videos").mkdir(parents=True)
    write_gopro_mp4(scene / "raw_videos" / "GH010001.MP4", frames(), fps=fps, width=640, height=480,
                    accl=ImuSeries(t_ns=t, xyz=acc), gyro=ImuSeries(t_ns=t, xyz=np.zeros_like(acc)),
                    serial="C3441000000001", start_time_ns=1_780_000_000 * 10**9)
    return scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", type=Path, default=Path(os.environ.get("UMI_DATA", "umi_data")) / "sessions" / "demo_cup")
    ap.add_argument("--short-s", type=float, default=10.0)
    ap.add_argument("--long-s", type=float, default=60.0)
    args = ap.parse_args()
    if args.scene.is_dir():
        r = _run_child(args.scene)
        minutes = r["video_s"] / 60
        print(f"scene {args.scene}: {r['video_s']:.1f} s of video ingested in {r['seconds']:.1f} s "
              f"-> {r['seconds'] / minutes:.1f} s per minute of video; peak RSS {r['peak_rss_mb']:.0f} MB")
    else:
        print(f"(no scene at {args.scene}; run `make demo` first for the per-scene figure)")
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        short = _synthetic_scene(Path(d), "short", args.short_s)
        long = _synthetic_scene(Path(d), "long", args.long_s)
        print(f"(wrote the two synthetic videos in {time.perf_counter() - t:.1f} s)")
        rs, rl = _run_child(short), _run_child(long)
    for name, r in (("short", rs), ("long", rl)):
        print(f"{name:>5}: {r['video_s']:6.1f} s of video, ingest {r['seconds']:5.1f} s "
              f"({r['seconds'] / (r['video_s'] / 60):.1f} s/min), peak RSS {r['peak_rss_mb']:.0f} MB")
    print(f"peak RSS ratio long/short: {rl['peak_rss_mb'] / rs['peak_rss_mb']:.2f} "
          f"for a {args.long_s / args.short_s:.0f}x longer video")


if __name__ == "__main__":
    main()
