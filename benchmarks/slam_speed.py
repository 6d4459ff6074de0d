"""SLAM speed and memory on this machine: processing seconds per second of video.

Usage: ``.venv/bin/python benchmarks/slam_speed.py [scene_dir] [--workers 2]`` (default
``$UMI_DATA/sessions/demo_cup``, made by ``make demo``). Prints, for mapping (the mapping
video) and for localization (all demo videos, ``--workers`` processes, plus one video alone
in one process), seconds of processing per second of video and the peak resident memory of
the process and of its worker processes. Issue D: localization within 2x real time.
"""

from __future__ import annotations

import argparse
import os
import resource
import time
from dataclasses import replace
from pathlib import Path

import pyarrow.compute as pc

from umi_ops.ingest.registry import scan_raw_videos
from umi_ops.ingest.videos import ingest_scene
from umi_ops.slam.stage import SlamConfig, localize_scene, map_scene


def _peak_mib(who: int) -> float:
    return resource.getrusage(who).ru_maxrss / 1024.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    root = Path(os.environ.get("UMI_DATA", Path(__file__).resolve().parents[1] / "umi_data"))
    ap.add_argument("scene_dir", nargs="?", type=Path, default=root / "sessions" / "demo_cup")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    scene_dir: Path = args.scene_dir
    if not (scene_dir / "raw_videos").is_dir():
        print(f"{scene_dir}: no scene there (run `make demo` first)")
        return 1
    scene = scene_dir.name
    res = ingest_scene(scene_dir, scan_raw_videos(scene_dir))
    rows = [r for r in res.videos.to_pylist() if r["status"] == "ok"]
    map_s = sum(float(r["duration_s"]) for r in rows if r["role"] == "mapping")
    demos = [r for r in rows if r["role"] == "demo"]
    demo_s = sum(float(r["duration_s"]) for r in demos)
    out = root / "tmp" / f"slam_speed_{scene}"
    cfg = SlamConfig(workers=args.workers)

    t = time.perf_counter()
    m = map_scene(scene, scene_dir, res.videos, res.frames, res.imu, out / "map", config=cfg, work_root=root / "tmp")
    t_map = time.perf_counter() - t
    ms = m["map_summary"].to_pylist()[0]
    print(f"mapping: {t_map:.1f} s for {map_s:.1f} s of mapping video = {t_map / map_s:.2f} s per s "
          f"({ms['status']}, {ms['n_keyframes']} keyframes); peak memory {_peak_mib(resource.RUSAGE_SELF):.0f} MiB")

    t = time.perf_counter()
    localize_scene(scene, scene_dir, res.videos, res.frames, res.imu, m["map_summary"], out / "csv", config=cfg)
    t_loc = time.perf_counter() - t
    print(f"localization, {len(demos)} demos in {args.workers} processes: {t_loc:.1f} s for {demo_s:.1f} s of video "
          f"= {t_loc / demo_s:.2f} s per s (real time = 1.0; aim <= 2.0); peak memory per worker "
          f"{_peak_mib(resource.RUSAGE_CHILDREN):.0f} MiB")

    one = demos[0]
    videos = res.videos.filter(pc.field("video_id") == one["video_id"])
    t = time.perf_counter()
    localize_scene(scene, scene_dir, videos, res.frames, res.imu, m["map_summary"], out / "csv1",
                   config=replace(cfg, workers=1))
    t_one = time.perf_counter() - t
    print(f"localization, one video in one process: {t_one:.1f} s for {one['duration_s']:.1f} s "
          f"= {t_one / float(one['duration_s']):.2f} s per s; peak memory {_peak_mib(resource.RUSAGE_SELF):.0f} MiB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
