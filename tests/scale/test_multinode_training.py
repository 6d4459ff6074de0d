"""``umi train`` under ``torchrun --nnodes 2`` (c10d rendezvous on loopback, two agents standing in for two
nodes): both end with identical parameters, and the checkpoint and validation figures are those of one process
training on the same global batch."""

from __future__ import annotations

import json
import os
import re
import subprocess
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from tests.policy.test_ddp import write_dataset
from tests.scale.conftest import BIN, free_port
from umi_ops.policy.checkpoint import CONFIG_FILE, MODEL_FILE
from umi_ops.policy.train import STATE_FILE

TINY = ["--max-steps", "4", "--warmup-steps", "1", "--val-every", "2", "--checkpoint-every", "2", "--snapshot-every", "2",
        "--val-fraction", "0.34", "--action-horizon", "8", "--n-action-steps", "4", "--seed", "5", "--no-progress",
        "--policy-override", "encoder_width=16", "--policy-override", "lowdim_embed_dim=8",
        "--policy-override", "unet_channels=[16,32]", "--policy-override", "step_embed_dim=16"]
DIGEST = re.compile(r"rank (\d) of 2: 4 steps, parameters sha256 ([0-9a-f]{64})")


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR",
                                                            "MASTER_PORT")}
    return {**env, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


def _weights(path: Path, prefix: str = "") -> dict[str, torch.Tensor]:
    return {k: v.double() for k, v in load_file(str(path)).items() if k.startswith(prefix)}


def _max_diff(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    assert a.keys() == b.keys()
    return max(float((a[k] - b[k]).abs().max()) for k in a)


@pytest.mark.slow
def test_torchrun_two_nodes_match_one_process_on_the_global_batch(tmp_path: Path) -> None:
    data = write_dataset(tmp_path / "data", lengths=(14, 12, 13, 11))
    single, multi = tmp_path / "single", tmp_path / "multi"
    one = subprocess.run([str(BIN / "umi"), "train", "--dataset", str(data), "--out", str(single),
                          "--batch-size", "4", *TINY], env=_env(), capture_output=True, text=True, timeout=300,
                         check=False)
    assert one.returncode == 0, one.stderr[-3000:]

    port = free_port()
    nodes = [subprocess.Popen(
        [str(BIN / "torchrun"), "--nnodes", "2", "--nproc-per-node", "1", "--rdzv-backend", "c10d",
         "--rdzv-endpoint", f"127.0.0.1:{port}", "--rdzv-id", "umi-test", "--no-python", str(BIN / "umi"), "train",
         "--dataset", str(data), "--out", str(multi), "--batch-size", "2", *TINY],
        env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for _ in range(2)]
    outs = []
    try:
        for p in nodes:
            outs.append(p.communicate(timeout=300)[0])
    finally:
        for p in nodes:
            if p.poll() is None:
                p.kill()
    assert [p.returncode for p in nodes] == [0, 0], "\n".join(o[-3000:] for o in outs)

    digests = dict(m.groups() for o in outs for m in DIGEST.finditer(o))
    assert sorted(digests) == ["0", "1"], outs  # one rank on each "node"
    assert digests["0"] == digests["1"]

    ema = _max_diff(_weights(single / MODEL_FILE), _weights(multi / MODEL_FILE))
    raw = _max_diff(_weights(single / STATE_FILE, "model."), _weights(multi / STATE_FILE, "model."))
    assert ema < 1e-5 and raw < 1e-5, f"the checkpoints differ by up to {ema} (EMA), {raw} (raw weights)"
    # not vacuous: two more steps moved the weights far more than the two runs differ
    moved = _max_diff(_weights(single / MODEL_FILE), _weights(single / "snapshots" / "step_000002" / MODEL_FILE))
    assert moved > 10 * ema, (moved, ema)

    va = json.loads((single / CONFIG_FILE).read_text())["val"]
    vb = json.loads((multi / CONFIG_FILE).read_text())["val"]
    assert va is not None and va.keys() == vb.keys()
    for k in va:
        assert vb[k] == pytest.approx(va[k], rel=1e-4, abs=1e-4), k
