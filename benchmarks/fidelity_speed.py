"""The per-scene chain at a real GoPro's fidelity, against the cost of decoding the video once.

Usage::

    .venv/bin/python benchmarks/fidelity_speed.py [--root DIR] [--demos 4] [--seed 7] [--reuse]
        [--camera hero9] [--work-width 640] [--executor auto] [--repeat 1] [--decode-every-frame]

Synthesizes (unless ``--reuse`` finds it in ``--root``) a ``cup_arrangement`` session with the
``hero9`` virtual camera (2704x2028 at 59.94 fps, 60 Mbit/s H.264, rolling shutter): mapping,
gripper calibration and ``--demos`` demonstrations. Then, in one run on this machine:

1. the **decode floor**: one PyAV decode pass over every video of the scene (frames decoded and
   dropped, the decoder's own threads), the least any pipeline that looks at every frame pays; measured
   before and after the chain and averaged (this shared machine's speed drifts by tens of percent);
2. the **chain**: ``umi run SCENE`` (the Dagster ``scene_job``, ingest through episodes, then the
   catalog) in a fresh data root holding only this scene, its wall time, and its peak memory (the
   resident memory of the process and all its children together, sampled every 0.2 s).

With ``--repeat N`` it runs N chains, each between two floors, and prints the median ratio as well.

Prints the ratio chain / floor (target <= 2.0) and the peak (target <= 4 GB), with the time of each
stage from the run's Dagster step statistics. Asserts nothing: these machines are shared.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import av
import psutil

from umi_ops.ingest.decode import DECODE_THREADS
from umi_ops.sim.session import CAMERAS, SynthConfig, synthesize

REPO = Path(__file__).resolve().parents[1]


def decode_floor(videos: list[Path]) -> tuple[float, int]:
    """Seconds to decode every frame of ``videos`` once (frames dropped), and the number of frames: the decoder's
    threads as ingest sets them (``DECODE_THREADS``, the fastest count for the decoding alone too)."""
    n = 0
    t = time.perf_counter()
    for p in videos:
        with av.open(str(p)) as c:
            s = c.streams.video[0]
            s.thread_type = "AUTO"
            s.codec_context.thread_count = DECODE_THREADS
            for _ in c.decode(s):
                n += 1
    return time.perf_counter() - t, n


def cpu_times() -> list[int]:
    """The machine's CPU time counters (``/proc/stat``'s first line, jiffies); empty where there is none."""
    try:
        return [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return []


def steal_fraction(before: list[int], after: list[int]) -> float:
    """Share of the CPU time between two :func:`cpu_times` that the hypervisor gave to other machines (the
    8th counter): how much a shared virtual machine's timings are disturbed."""
    if len(before) < 8 or len(after) < 8:
        return float("nan")
    d = [b - a for a, b in zip(before, after, strict=False)]
    return d[7] / max(sum(d[:8]), 1)


class PeakMemory:
    """Samples the summed resident memory of a process and its descendants until stopped."""

    def __init__(self, pid: int, every_s: float = 0.2) -> None:
        self.proc, self.every_s, self.peak = psutil.Process(pid), every_s, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                procs = [self.proc, *self.proc.children(recursive=True)]
            except psutil.NoSuchProcess:
                return
            total = 0
            for p in procs:
                try:
                    total += p.memory_info().rss
                except psutil.Error:
                    pass
            self.peak = max(self.peak, total)
            self._stop.wait(self.every_s)

    def stop(self) -> int:
        self._stop.set()
        self._thread.join()
        return self.peak


def step_seconds(root: Path) -> list[tuple[str, float]]:
    """(step, seconds) of the newest scene_job run in ``root``'s Dagster instance."""
    from pipelines.run import instance_for

    instance = instance_for(root)
    runs = [r for r in instance.get_runs(limit=20) if r.job_name == "scene_job"]
    if not runs:
        return []
    stats = instance.get_run_step_stats(runs[0].run_id)
    return [(s.step_key, (s.end_time or 0) - (s.start_time or 0)) for s in sorted(stats, key=lambda s: s.start_time or 0)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", type=Path, default=None, help="where the session is synthesized (default: a temp folder)")
    ap.add_argument("--scene", default="hero9_cup")
    ap.add_argument("--demos", type=int, default=4)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--camera", default="hero9", choices=sorted(CAMERAS))
    ap.add_argument("--reuse", action="store_true", help="reuse the session already synthesized in --root")
    ap.add_argument("--work-width", type=int, default=None,
                    help="working resolution (px wide) of the proxies (default: umi_ops.ingest.proxy.WORK_WIDTH)")
    ap.add_argument("--executor", default="auto", choices=["auto", "in-process", "multiprocess"],
                    help="umi run --executor (default auto)")
    ap.add_argument("--decode-every-frame", action="store_true",
                    help="ingest decodes every frame (UMI_DECODE_EVERY_FRAME=1), as for a stream of I and P frames "
                         "only, whose frames are all references")
    ap.add_argument("--repeat", type=int, default=1,
                    help="chains to run, each between two floors (the machine's speed drifts): prints the median")
    args = ap.parse_args()
    root = args.root or Path(tempfile.mkdtemp(prefix="umi_fidelity_"))
    scene_dir = root / "sessions" / args.scene
    cfg = SynthConfig(**CAMERAS[args.camera], scene=args.scene, demos=args.demos, seed=args.seed, data_root=root)
    if not (args.reuse and (scene_dir / "raw_videos").is_dir()):
        t = time.perf_counter()
        synthesize(cfg)
        print(f"synthesized {scene_dir} in {time.perf_counter() - t:.0f} s")
    videos = sorted(p for p in (scene_dir / "raw_videos").iterdir() if p.suffix.upper() == ".MP4")
    with av.open(str(videos[0])) as c:
        s = c.streams.video[0]
        mode = f"{s.codec_context.width}x{s.codec_context.height} @ {float(s.average_rate):.2f} fps, {s.codec_context.name}"
    size = sum(p.stat().st_size for p in videos)
    print(f"scene {args.scene}: {len(videos)} videos, {mode}, {size / 1e9:.2f} GB")

    floor_before, n_frames = decode_floor(videos)
    print(f"decode floor (before the chain): {floor_before:.1f} s for {n_frames} frames "
          f"({n_frames / floor_before:.1f} frames/s)")
    ratios: list[float] = []
    for rep in range(args.repeat):
        if args.repeat > 1:
            print(f"--- chain {rep + 1}/{args.repeat}")
        result = run_chain(args, root, scene_dir, videos, floor_before)
        if result is None:
            return 1
        ratios.append(result[0])
        floor_before = result[1]  # the floor after this chain is the one before the next
    if len(ratios) > 1:
        print(f"chain / decode floor, {len(ratios)} chains each between its two floors: "
              f"{', '.join(f'{r:.2f}' for r in ratios)}; median {statistics.median(ratios):.2f} (target <= 2.0)")
    return 0


def run_chain(args: argparse.Namespace, root: Path, scene_dir: Path, videos: list[Path],
              floor_before: float) -> tuple[float, float] | None:
    """One ``umi run`` of the scene in a fresh data root, then the floor again: (chain / mean floor, floor after);
    None when the run failed."""
    # The chain in a fresh data root holding only this scene (a link to its folder: raw inputs untouched).
    run_root = Path(tempfile.mkdtemp(prefix="umi_fidelity_run_", dir=root))
    (run_root / "sessions").mkdir()
    (run_root / "sessions" / args.scene).symlink_to(scene_dir.resolve(), target_is_directory=True)
    env = dict(os.environ, UMI_DATA=str(run_root), DAGSTER_HOME=str(run_root / "dagster_home"))
    if args.work_width:
        env["UMI_WORK_WIDTH"] = str(args.work_width)
    if args.decode_every_frame:
        env["UMI_DECODE_EVERY_FRAME"] = "1"
    umi = Path(sys.executable).with_name("umi")
    cpu_before = cpu_times()
    t = time.perf_counter()
    proc = subprocess.Popen([str(umi), "run", args.scene, "--data-root", str(run_root), "--executor", args.executor],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    mem = PeakMemory(proc.pid)
    out, _ = proc.communicate()
    chain_s = time.perf_counter() - t
    peak = mem.stop()
    print(out.rstrip())
    if proc.returncode != 0:
        print(f"umi run failed (exit {proc.returncode})")
        return None
    print("stage seconds (Dagster step statistics):")
    for step, sec in step_seconds(run_root):
        print(f"  {step:<28} {sec:7.1f} s")
    steal = steal_fraction(cpu_before, cpu_times())
    floor_after, _ = decode_floor(videos)
    floor_s = (floor_before + floor_after) / 2
    print(f"decode floor (after the chain): {floor_after:.1f} s; mean {floor_s:.1f} s")
    print(f"chain (umi run, ingest through episodes and the catalog): {chain_s:.1f} s "
          f"(CPU time stolen by the host meanwhile: {steal:.0%})")
    print(f"chain / decode floor: {chain_s / floor_s:.2f} (target <= 2.0)")
    print(f"peak memory (process tree, resident): {peak / 2**30:.2f} GiB (target <= 4 GB = {4e9 / 2**30:.2f} GiB)")
    shutil.rmtree(run_root / "dagster_home", ignore_errors=True)
    return chain_s / floor_s, floor_after


if __name__ == "__main__":
    raise SystemExit(main())
