"""Many scenes at once: 4 small virtual scenes processed (a) one after another in this process, (b) through the
instance's run queue with 2 concurrent runs (the Dagster daemon launching each run in its own process), (c) on
a Dask cluster with 2 worker processes; the wall time of each, the speed-up over (a), the peak memory of the
whole process tree, and whether every mode wrote the same bytes.

    .venv/bin/python benchmarks/scale_scenes.py [--out DIR] [--scenes 4] [--demos 1]

Each mode starts from the raw scenes at the same paths (the artifacts and the catalog of the previous mode
removed), so their Parquet can be compared byte for byte. The scenes are rendered once into ``OUT/umi_data``
(320x240, one demo each, different seeds) and reused by a later call.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from fractions import Fraction
from pathlib import Path
from typing import Any, Self

import psutil

OUT = Path(__file__).parent / "out" / "scale_scenes"
BIN = Path(sys.executable).parent


class PeakMemory:
    """The peak of the summed resident memory of this process and all its descendants, sampled every 0.2 s."""

    def __init__(self) -> None:
        self.peak = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._loop, daemon=True)

    def _loop(self) -> None:
        me = psutil.Process()
        while not self._stop.wait(0.2):
            total = 0
            for p in [me, *me.children(recursive=True)]:
                try:
                    total += p.memory_info().rss
                except psutil.Error:
                    pass
            self.peak = max(self.peak, total)

    def __enter__(self) -> Self:
        self._t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._t.join()


def render(root: Path, scenes: list[str], demos: int) -> None:
    from umi_ops.sim.session import SynthConfig, synthesize

    for i, s in enumerate(scenes):
        if (root / "sessions" / s / "COPY_COMPLETE").exists():
            continue
        print(f"rendering {s} ...", flush=True)
        synthesize(SynthConfig(task="cup_arrangement", scene=s, demos=demos, seed=100 + i, data_root=root,
                               width=320, height=240, fps=Fraction(30000, 1001), mapping_s=6.0,
                               calibration_cycles=5, workers=2))


def digests(root: Path) -> dict[str, str]:
    files = sorted((root / "artifacts").rglob("*.parquet"))
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files
            if "pictures" not in p.parts}


def fresh_instance(home: Path) -> Any:
    from pipelines.run import instance_for

    shutil.rmtree(home, ignore_errors=True)
    os.environ["DAGSTER_HOME"] = str(home)  # the instance of this mode (the daemon and workers read it too)
    return instance_for(home.parent)


def clean(root: Path) -> None:
    shutil.rmtree(root / "artifacts", ignore_errors=True)
    (root / "catalog.duckdb").unlink(missing_ok=True)


def sequential(root: Path, scenes: list[str], home: Path) -> bool:
    from pipelines.run import materialize_scene

    instance = fresh_instance(home)
    return all(materialize_scene(s, instance, root=root).success for s in scenes)


def queued(root: Path, scenes: list[str], home: Path) -> bool:
    from pipelines.queue import daemon, run_slots, submit_scenes, wait_for_runs
    from pipelines.run import rebuild_catalog

    instance = fresh_instance(home)
    print(f"  queue: {run_slots(instance)} runs at once", flush=True)
    runs = submit_scenes(instance, scenes, root)
    with daemon(instance, home / "daemon.log"):
        outcomes = wait_for_runs(instance, runs, say=lambda line: print("  " + line, flush=True))
    return all(o.status == "SUCCESS" for o in outcomes) and rebuild_catalog(instance, root).success


def on_dask(root: Path, scenes: list[str], home: Path) -> bool:
    from contextlib import ExitStack

    from distributed import Client

    fresh_instance(home)
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False", "OMP_NUM_THREADS": "1"}
    port = 18700 + os.getpid() % 1000
    address = f"tcp://127.0.0.1:{port}"
    with tempfile.TemporaryDirectory() as logs, ExitStack() as files:
        def log(name: str) -> Any:
            return files.enter_context(open(f"{logs}/{name}.log", "wb"))

        procs = [subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                   "--no-dashboard"], env=env, stdout=log("scheduler"), stderr=subprocess.STDOUT)]
        try:
            time.sleep(3)
            procs += [subprocess.Popen([str(BIN / "dask"), "worker", address, "--nthreads", "1", "--no-dashboard",
                                        "--name", f"w{i}"], env=env, stdout=log(f"w{i}"), stderr=subprocess.STDOUT)
                      for i in range(2)]
            with Client(address, timeout=60) as c:
                c.wait_for_workers(2, timeout=60)
            # one `umi run SCENE --scheduler` per scene at once (each run's steps are tasks on the two workers)
            runs = [subprocess.Popen([str(BIN / "umi"), "run", s, "--scheduler", address, "--data-root", str(root)],
                                     env={**env, "DAGSTER_HOME": str(home)}, stdout=subprocess.DEVNULL,
                                     stderr=log(s)) for s in scenes]
            return all(p.wait() == 0 for p in runs)
        finally:
            for p in reversed(procs):
                p.terminate()
                p.wait(timeout=30)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--demos", type=int, default=1)
    args = ap.parse_args()
    root = (args.out / "umi_data").resolve()
    scenes = [f"scale{i}" for i in range(args.scenes)]
    render(root, scenes, args.demos)
    modes: list[tuple[str, Callable[[Path, list[str], Path], bool]]] = [
        ("sequential, in process", sequential), ("queue, 2 concurrent runs", queued),
        ("Dask, 2 workers", on_dask)]
    results: list[tuple[str, float, float, bool, dict[str, str]]] = []
    for name, fn in modes:
        clean(root)
        print(f"{name} ...", flush=True)
        t0 = time.perf_counter()
        with PeakMemory() as mem:
            ok = fn(root, scenes, args.out / "homes" / name.split(",")[0].lower())
        wall = time.perf_counter() - t0
        results.append((name, wall, mem.peak / 2**30, ok, digests(root)))
    base = results[0][1]
    print(f"\n{len(scenes)} scenes ({args.demos} demo each, 320x240), {os.cpu_count()} cores")
    print(f"{'mode':28s} {'wall s':>8s} {'speed-up':>9s} {'peak GiB':>9s}  ok  same bytes as sequential")
    for name, wall, peak, ok, dig in results:
        same = dig == results[0][4] and bool(dig)
        print(f"{name:28s} {wall:8.1f} {base / wall:8.2f}x {peak:9.2f}  {'yes' if ok else 'NO':3s} "
              f"{'yes' if same else 'NO'} ({len(dig)} files)")
    return 0 if all(r[3] for r in results) else 1


if __name__ == "__main__":
    raise SystemExit(main())
