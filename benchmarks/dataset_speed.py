"""Dataset builder speed and memory: N and 2N episodes from one small virtual session.

Synthesizes a 1-gripper session (default 320x240, one demo) under a temporary folder, cuts
its demo's ground truth into episodes at 10 Hz, then builds datasets (zarr + LeRobot,
224x224) of N and 2N episodes that reuse that demo video, and prints the time per 100
episodes, frames per second, and peak memory (tracemalloc peak, and the peak RSS of the
process that ran the build, from ``resource.getrusage``: every build, and the rendering,
runs in a fresh process). Equal peaks for N and 2N show that memory does not grow with the
dataset size.

    python benchmarks/dataset_speed.py [--episodes 100] [--steps 50] [--width 320 --height 240]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import resource
import sys
import tempfile
import time
import tracemalloc
from concurrent.futures import ProcessPoolExecutor
from fractions import Fraction
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

os.environ.setdefault("MUJOCO_GL", "osmesa")


def _session(root: Path, width: int, height: int) -> tuple[Path, str]:
    from umi_ops.sim.session import SynthConfig, synthesize

    cfg = SynthConfig(task="cup_arrangement", scene="bench", demos=1, seed=3, grippers=1, data_root=root,
                      width=width, height=height, fps=Fraction(30000, 1001), mapping_s=3.0, calibration_cycles=5,
                      workers=1)
    s = synthesize(cfg)
    demo = next(v for v in s.videos if v["role"] == "demo")
    return s.scene_dir, demo["file_name"]


def _tables(scene_dir: Path, file_name: str, n_episodes: int, steps_per_episode: int
            ) -> tuple[pa.Table, pa.Table, pa.Table]:
    from umi_ops import se3
    from umi_ops.episodes.cut import EPISODES_SCHEMA, STEPS_SCHEMA

    stem = Path(file_name).stem
    vid = f"bench/{stem}"
    gt = pq.read_table(scene_dir / "ground_truth" / f"{stem}.parquet")
    t = gt.column("t_ns").to_numpy()
    grid = np.arange(t[0], t[-1], 100_000_000, dtype=np.int64)
    near = np.abs(t[None, :] - grid[:, None]).argmin(axis=1)
    n = min(steps_per_episode, len(grid))
    eps, steps = [], {c: [] for c in STEPS_SCHEMA.names}  # type: ignore[var-annotated]
    for e in range(n_episodes):
        a = (e * 7) % max(1, len(grid) - n + 1)  # episodes start at different places of the same video
        eid = f"bench/ep{e:05d}"
        eps.append({"scene": "bench", "episode_id": eid, "n_grippers": 1, "video_ids": vid, "start_t_ns": int(grid[a]),
                    "end_t_ns": int(grid[a + n - 1]), "duration_s": (n - 1) / 10, "n_steps": n, "valid": True,
                    "reject_reason": None})
        rows = near[a:a + n]
        steps["episode_id"] += [eid] * n
        steps["step_idx"] += list(range(n))
        steps["robot_idx"] += [0] * n
        steps["t_ns"] += grid[a:a + n].tolist()
        steps["video_id"] += [vid] * n
        steps["frame_idx"] += gt.column("frame_idx").to_numpy()[rows].tolist()
        steps["gripper_width"] += gt.column("gripper_width").to_numpy()[rows].tolist()
        for c in se3.pose_column_names("tcp"):
            steps[c] += gt.column(c).to_numpy()[rows].tolist()
        for c in se3.pose_column_names("rel"):  # one gripper: no relative pose
            steps[c] += [None] * n
    videos = pa.table({"video_id": [vid], "path": [str(scene_dir / "raw_videos" / file_name)]})
    return (pa.Table.from_pylist(eps, schema=EPISODES_SCHEMA), pa.table(steps, schema=STEPS_SCHEMA), videos)


def _rss_mb() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    return r / 1024.0 if sys.platform != "darwin" else r / 1024.0**2


def _build(scene_dir: Path, demo: str, n: int, steps: int, out: Path, image: int, lerobot: bool, zarr: bool
           ) -> tuple[int, float, int, float, int]:
    """One build in a fresh process: (frames, seconds, tracemalloc peak B, peak RSS MB, bytes written)."""
    from umi_ops.datasets import DatasetConfig, build_dataset

    eps, st, videos = _tables(scene_dir, demo, n, steps)
    cfg = DatasetConfig(image_width=image, image_height=image, export_lerobot=lerobot, export_zarr=zarr)
    tracemalloc.start()
    t = time.perf_counter()
    info = build_dataset(eps, st, videos, out, cfg)
    dt = time.perf_counter() - t
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return info.n_frames, dt, peak, _rss_mb(), size


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=100, help="N (the second build has 2N)")
    ap.add_argument("--steps", type=int, default=50, help="steps per episode (10 Hz)")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--image", type=int, default=224, help="output image side")
    ap.add_argument("--no-lerobot", action="store_true")
    ap.add_argument("--no-zarr", action="store_true")
    args = ap.parse_args()
    ctx = mp.get_context("spawn")

    with tempfile.TemporaryDirectory(prefix="dataset_speed-") as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        with ProcessPoolExecutor(1, mp_context=ctx) as ex:  # rendering's memory stays out of the builds' RSS
            scene_dir, demo = ex.submit(_session, root, args.width, args.height).result()
        print(f"session {args.width}x{args.height} synthesized in {time.perf_counter() - t0:.1f} s")
        rows = []
        for n in (args.episodes, 2 * args.episodes):
            with ProcessPoolExecutor(1, mp_context=ctx) as ex:  # a fresh process per build: its own peak RSS
                res = ex.submit(_build, scene_dir, demo, n, args.steps, root / f"ds{n}", args.image,
                                not args.no_lerobot, not args.no_zarr).result()
            rows.append((n, *res))
        print(f"\n{'episodes':>8} {'frames':>7} {'time s':>7} {'s/100 ep':>8} {'frames/s':>8} "
              f"{'tracemalloc peak MB':>19} {'peak RSS MB':>11} {'dataset MB':>10}")
        for n, frames, dt, peak, rss, size in rows:
            print(f"{n:>8} {frames:>7} {dt:>7.1f} {dt / n * 100:>8.1f} {frames / dt:>8.1f} {peak / 2**20:>19.1f} "
                  f"{rss:>11.0f} {size / 2**20:>10.1f}")
        exports = [name for name, on in (("zarr", not args.no_zarr), ("lerobot", not args.no_lerobot)) if on]
        print(f"\nimages {args.image}x{args.image}, {args.steps} steps per episode, exports: {' + '.join(exports)}")


if __name__ == "__main__":
    main()
