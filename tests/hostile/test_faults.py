"""Faults and determinism: a materialization killed with SIGKILL in the middle of each heavy stage (SLAM,
dataset build, training), then run again, ends with the artifacts of an uninterrupted run; the whole
chain run twice on the same scene gives byte-identical Parquet for every table up to ``filtered_episodes``.

The chain runs in child processes (``umi run``, ``umi dataset``, a training materialization), killed as
the OS kills them (no exception, no cleanup).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest

from umi_ops.catalog import query

REPO = Path(__file__).resolve().parents[2]
SCENE = "k"


def _env(root: Path) -> dict[str, str]:
    return {**os.environ, "UMI_DATA": str(root), "DAGSTER_HOME": str(root / "dagster_home"), "MUJOCO_GL": "osmesa"}


def _umi(*args: str) -> list[str]:
    return [str(Path(sys.executable).with_name("umi")), *args]


def _kill_when(cmd: list[str], root: Path, ready: Callable[[str], bool], timeout: float = 300) -> str:
    """Start ``cmd``; SIGKILL its whole process group as soon as ``ready(output so far)`` holds (checked per
    output line and every 20 ms). Returns the output; fails if the command ended before it was killed."""
    (root / "dagster_home").mkdir(parents=True, exist_ok=True)
    log = root / f"kill-{time.monotonic_ns()}.log"
    with open(log, "w") as out:
        p = subprocess.Popen(cmd, env=_env(root), stdout=out, stderr=subprocess.STDOUT, cwd=REPO,
                             start_new_session=True)
        t0 = time.monotonic()
        try:
            while p.poll() is None and time.monotonic() - t0 < timeout:
                if ready(log.read_text(errors="replace")):
                    os.killpg(p.pid, signal.SIGKILL)
                    break
                time.sleep(0.02)
        finally:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    text = log.read_text(errors="replace")
    log.unlink()
    assert p.returncode == -signal.SIGKILL, f"ended before the kill (rc {p.returncode}):\n{text[-3000:]}"
    return text


def _run(cmd: list[str], root: Path) -> subprocess.CompletedProcess[str]:
    (root / "dagster_home").mkdir(parents=True, exist_ok=True)
    r = subprocess.run(cmd, env=_env(root), capture_output=True, text=True, cwd=REPO, timeout=600, check=False)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r


def _parquet_digests(root: Path) -> dict[str, str]:
    """sha256 of every Parquet artifact of the scene, by path under the data root."""
    art = root / "artifacts"
    files = sorted(art.glob(f"*/{SCENE}.parquet")) + sorted(art.glob(f"*/{SCENE}/*.parquet"))
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


def _tree_digests(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _outputs_only(root: Path) -> None:
    """Back to a data root with nothing but its sessions, as a fresh machine would have it."""
    for p in root.iterdir():
        if p.name != "sessions":
            shutil.rmtree(p) if p.is_dir() else p.unlink()


def _no_temp_left(folder: Path) -> None:
    left = [p for p in folder.rglob(".*") if ".tmp" in p.name]
    assert not left, left


@pytest.fixture(scope="module")
def chain(slam_session: Any, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The scene through ``umi run`` from scratch; then from scratch again, killed in the middle of SLAM
    (the map's global SfM) and re-run: a second, independent computation of every asset."""
    root = tmp_path_factory.mktemp("faults") / "umi_data"
    shutil.copytree(slam_session.scene_dir, root / "sessions" / SCENE)
    _run(_umi("run", SCENE), root)
    first = _parquet_digests(root)
    _outputs_only(root)
    killed = _kill_when(_umi("run", SCENE), root, lambda out: "global SfM" in out)
    after_kill = _parquet_digests(root)
    partial = [str(p) for p in (root / "artifacts").rglob("*.parquet") if not _readable(p)]
    _run(_umi("run", SCENE), root)
    return {"root": root, "first": first, "killed": killed, "after_kill": after_kill,
            "partial": partial, "resumed": _parquet_digests(root)}


def _readable(p: Path) -> bool:
    try:
        pq.read_table(p)
    except Exception:  # noqa: BLE001 - any failure to read is what we look for
        return False
    return True


def test_the_chain_twice_gives_byte_identical_parquet(chain: dict[str, Any]) -> None:
    """Every asset of the second computation (the re-run after the kill recomputes them all, from a data
    root that held nothing but the sessions) is byte-identical to the first."""
    first, second = chain["first"], chain["resumed"]
    tables = {k.split("/")[1] for k in first}
    for asset in ("video_timestamps", "tag_detections", "gripper_calibration", "scene_map",
                  "localized_trajectories", "filtered_episodes"):
        assert asset in tables, (asset, sorted(tables))
    assert len(first) >= 10 and first == second


def test_sigkill_in_slam_then_rerun_gives_the_uninterrupted_artifacts(chain: dict[str, Any]) -> None:
    assert "scene_map" in chain["killed"]
    # The kill left no half-written artifact, and no SLAM output at all (it was never finished).
    assert chain["partial"] == []
    assert not any("scene_map" in k or "localized_trajectories" in k for k in chain["after_kill"])
    assert chain["resumed"] == chain["first"]
    _no_temp_left(chain["root"] / "artifacts")
    _no_temp_left(chain["root"] / "tmp")


def test_sigkill_in_dataset_build_then_rerun_gives_the_same_dataset(chain: dict[str, Any]) -> None:
    root = chain["root"]
    out = root / "artifacts" / "training_dataset" / "default"
    _run(_umi("dataset", "--scene", SCENE, "--image-size", "96"), root)
    want = _tree_digests(out)
    assert any(k.startswith("replay_buffer.zarr") for k in want) and any(k.startswith("lerobot") for k in want)
    shutil.rmtree(out)
    # Killed while the dataset is being written (its temporary folder exists), then run again.
    _kill_when(_umi("dataset", "--scene", SCENE, "--image-size", "96"), root,
               lambda _: any(p.name.startswith(".default.tmp") for p in out.parent.iterdir()))
    assert not out.exists()  # nothing half-built under the final name
    _run(_umi("dataset", "--scene", SCENE, "--image-size", "96"), root)
    assert _tree_digests(out) == want
    _no_temp_left(out.parent)


def test_sigkill_in_training_resumes_to_the_uninterrupted_weights(chain: dict[str, Any]) -> None:
    import torch
    from safetensors.torch import load_file

    root = chain["root"]
    if not (root / "artifacts" / "training_dataset" / "default").exists():
        _run(_umi("dataset", "--scene", SCENE, "--image-size", "96"), root)

    script = ("import json, sys; from pathlib import Path; "
              "from pipelines.run import instance_for, materialize_asset_job; "
              "r = materialize_asset_job(instance_for(Path(sys.argv[1])), 'training_job', 'trained_checkpoint', "
              "json.loads(sys.argv[2])); print(r.failed_steps); sys.exit(0 if r.success else 1)")

    def job(name: str) -> list[str]:  # the trained_checkpoint materialization, in a child process
        cfg = {"name": name, "max_steps": 8, "batch_size": 2, "val_fraction": 0.0}
        return [sys.executable, "-c", script, str(root), json.dumps(cfg)]

    _run(job("straight"), root)
    killed = root / "checkpoints" / "killed"

    def past_first_checkpoint(_: str) -> bool:
        try:
            return json.loads((killed / "config.json").read_text())["step"] >= 2
        except (FileNotFoundError, json.JSONDecodeError, KeyError):
            return False

    _kill_when(job("killed"), root, past_first_checkpoint)
    step = json.loads((killed / "config.json").read_text())["step"]
    assert 2 <= step < 8
    _run(job("killed"), root)
    assert json.loads((killed / "config.json").read_text())["step"] == 8
    a, b = load_file(root / "checkpoints" / "straight" / "model.safetensors"), load_file(killed / "model.safetensors")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    _, rows = query(root, "SELECT count(*) FROM episodes WHERE valid")
    assert rows[0][0] >= 1
