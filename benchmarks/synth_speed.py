"""Rendering speed of the virtual gripper: seconds of rendering per second of video.

    .venv/bin/python benchmarks/synth_speed.py            # one demo video, default settings, 1 process
    .venv/bin/python benchmarks/synth_speed.py --session  # the whole default session (make demo's)

Prints the figures; asserts nothing (these machines are shared and noisy).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from umi_ops.sim.session import SynthConfig, render_video, schedule, synthesize


def one_video(cfg: SynthConfig) -> None:
    jobs = [j for j in schedule(cfg) if j.role == "demo"][:1]
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "raw_videos").mkdir()
        t = time.perf_counter()
        info = render_video(cfg, jobs[0], Path(d))
        dt = time.perf_counter() - t
    video_s = info["duration_s"]
    print(f"resolution {cfg.width}x{cfg.height} @ {float(cfg.fps):.2f} fps, faces {cfg.face_size}px, "
          f"mirrors {'on' if cfg.mirrors else 'off'}")
    print(f"one demo video: {video_s:.1f} s of video, {info['n_frames']} frames, rendered in {dt:.1f} s "
          f"(1 process, incl. scene build)")
    print(f"seconds of rendering per second of video: {dt / video_s:.2f}")
    print(f"frames per second: {info['n_frames'] / dt:.1f}")


def session(cfg: SynthConfig) -> None:
    with tempfile.TemporaryDirectory() as d:
        s = synthesize(SynthConfig(**{**cfg.__dict__, "data_root": Path(d), "scene": "bench"}))
    video_s = sum(v["duration_s"] for v in s.videos)
    print(f"default session: {len(s.videos)} videos, {video_s:.1f} s of video, {s.n_frames} frames, "
          f"{s.seconds:.1f} s wall with {cfg.workers} workers")
    print(f"seconds of rendering per second of video (wall): {s.seconds / video_s:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--session", action="store_true", help="render the whole default session")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--no-mirrors", action="store_true")
    args = ap.parse_args()
    cfg = SynthConfig(width=args.width, height=args.height, mirrors=not args.no_mirrors)
    (session if args.session else one_video)(cfg)


if __name__ == "__main__":
    main()
