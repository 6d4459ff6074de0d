"""Two-process DistributedDataParallel training on CPU (gloo): every rank ends with the same parameters."""

from __future__ import annotations

import socket
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
from safetensors.torch import load_file, save_file
from scipy.spatial.transform import Rotation

from umi_ops.datasets.zarr_export import ReplayBufferWriter
from umi_ops.policy.checkpoint import CONFIG_FILE, MODEL_FILE, load_policy
from umi_ops.policy.train import STATE_FILE, TrainConfig, train

HW = (32, 32)
WORLD = 2


def write_dataset(root: Path, n_robots: int = 1, lengths: tuple[int, ...] = (12, 10, 11), seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    w = ReplayBufferWriter(root / "replay_buffer.zarr", n_robots, HW, image_codec="blosc",
                           attrs={"umi_ops": {"fps": 20, "n_robots": n_robots}})
    for n in lengths:
        low: dict[str, np.ndarray] = {}
        for i in range(n_robots):
            pos = np.cumsum(rng.normal(scale=0.01, size=(n, 3)), axis=0)
            rv = (Rotation.from_rotvec(rng.normal(size=3))
                  * Rotation.from_rotvec(np.cumsum(rng.normal(scale=0.05, size=(n, 3)), axis=0))).as_rotvec()
            low[f"robot{i}_eef_pos"] = pos.astype(np.float32)
            low[f"robot{i}_eef_rot_axis_angle"] = rv.astype(np.float32)
            low[f"robot{i}_gripper_width"] = rng.uniform(0.0, 0.08, (n, 1)).astype(np.float32)
            low[f"robot{i}_demo_start_pose"] = np.tile(np.r_[pos[0], rv[0]], (n, 1))
            low[f"robot{i}_demo_end_pose"] = np.tile(np.r_[pos[-1], rv[-1]], (n, 1))
        w.begin_episode(n, low)
        for c in range(n_robots):
            w.write_images(c, 0, rng.integers(0, 255, size=(n, *HW, 3), dtype=np.uint8))
        w.end_episode()
    return root


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _config() -> TrainConfig:
    return TrainConfig(
        max_steps=3, batch_size=3, warmup_steps=1, val_every=3, checkpoint_every=3, log_every=1, val_fraction=0.34,
        val_batches=1, action_horizon=8, n_action_steps=4, seed=5,
        policy_overrides={"encoder_width": 16, "lowdim_embed_dim": 8, "unet_channels": (16, 32), "step_embed_dim": 16},
    )


def _worker(rank: int, data: str, out: str, dump: str, port: int) -> None:
    import os

    os.environ.update({"RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": str(WORLD),
                       "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    torch.set_num_threads(1)
    res = train(data, out, _config(), progress=False)
    save_file({k: v.contiguous() for k, v in res.model.state_dict().items()}, f"{dump}/rank{rank}.safetensors")
    save_file({k: v.contiguous() for k, v in res.policy.state_dict().items()}, f"{dump}/ema{rank}.safetensors")
    losses = torch.tensor([v for _, v in res.loss_history])
    save_file({"losses": losses, "val": torch.tensor([len(res.val_history)])}, f"{dump}/loss{rank}.safetensors")


@pytest.mark.slow
def test_ddp_two_processes_gloo_identical_parameters(tmp_path: Path) -> None:
    data = write_dataset(tmp_path / "data")
    out, dump = tmp_path / "run", tmp_path / "dump"
    dump.mkdir()
    mp.spawn(_worker, args=(str(data), str(out), str(dump), _free_port()), nprocs=WORLD, join=True)
    raw = [load_file(str(dump / f"rank{r}.safetensors")) for r in range(WORLD)]
    ema = [load_file(str(dump / f"ema{r}.safetensors")) for r in range(WORLD)]
    for k in raw[0]:
        assert torch.equal(raw[0][k], raw[1][k]), k
        assert torch.equal(ema[0][k], ema[1][k]), k
    # each rank saw its own shard: the per-rank losses differ, yet the averaged gradients kept them in step
    losses = [load_file(str(dump / f"loss{r}.safetensors")) for r in range(WORLD)]
    assert not torch.equal(losses[0]["losses"], losses[1]["losses"])
    assert int(losses[0]["val"]) == 1 and int(losses[1]["val"]) == 0  # only rank 0 validates
    # rank 0 wrote the checkpoint; it is the EMA model every rank holds
    assert sorted(p.name for p in out.iterdir()) == [CONFIG_FILE, MODEL_FILE, STATE_FILE]
    saved = load_file(str(out / MODEL_FILE))
    assert torch.equal(saved["unet.final.1.weight"], ema[0]["unet.final.1.weight"])
    torch.manual_seed(5)
    assert load_policy(out).config.n_cameras == 1
