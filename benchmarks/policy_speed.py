"""Diffusion Policy speed: training samples per second and inference latency, small and paper presets.

Inference: one ``predict_action`` call, DDIM 16 steps, batch 1, 2 observation steps, one camera at
224x224, eval mode (median and 90th percentile of ``--runs`` calls after two warm-up calls).
Training: forward (augmentation, encoder, U-Net, loss) + backward + AdamW step on a synthetic batch
of the same shapes (``--train-batch`` samples; bf16 autocast on CUDA), samples/s over ``--train-steps``.
The data loader is not timed. Runs on CPU and, when one is available, on CUDA.

Run: ``python benchmarks/policy_speed.py [--threads N] [--presets small paper] [--cpu-only]``.
The load average is printed: on a shared machine other work slows every figure.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch

from umi_ops.policy.model import DiffusionPolicy, policy_config
from umi_ops.policy.normalizer import Normalizer
from umi_ops.policy.representation import layout


def _normalizer(n_robots: int) -> Normalizer:
    lay = layout(n_robots)
    mins, maxs, ident = {}, {}, {}
    for key, lk in (("lowdim", "obs"), ("action", "action")):
        kinds = lay.kinds(lk)  # type: ignore[arg-type]
        mins[key], maxs[key] = -np.ones(len(kinds)), np.ones(len(kinds))
        ident[key] = np.array([k == "rot6d" for k in kinds])
    return Normalizer.from_range(mins, maxs, ident)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def bench(preset: str, device: torch.device, runs: int, train_batch: int, train_steps: int) -> dict[str, float]:
    lay = layout(1)
    cfg = policy_config(preset, lay.action_dim, lay.obs_dim, n_cameras=1, image_size=224)
    torch.manual_seed(0)
    model = DiffusionPolicy(cfg, _normalizer(1)).to(device)
    n_params = sum(p.numel() for p in model.parameters())
    g = torch.Generator().manual_seed(0)
    obs = {
        "images": torch.randint(0, 256, (1, 1, 2, 3, 224, 224), generator=g, dtype=torch.uint8).to(device),
        "lowdim": (torch.rand(1, 2, lay.obs_dim, generator=g) * 2 - 1).to(device),
    }
    model.eval()
    times = []
    for i in range(runs + 2):
        _sync(device)
        t0 = time.perf_counter()
        model.predict_action(obs, generator=torch.Generator().manual_seed(i))
        _sync(device)
        if i >= 2:
            times.append(time.perf_counter() - t0)
    batch = {
        "images": torch.randint(0, 256, (train_batch, 1, 2, 3, 224, 224), generator=g, dtype=torch.uint8).to(device),
        "lowdim": (torch.rand(train_batch, 2, lay.obs_dim, generator=g) * 2 - 1).to(device),
        "action": (torch.rand(train_batch, cfg.action_horizon, lay.action_dim, generator=g) * 2 - 1).to(device),
    }
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=3e-4, betas=(0.95, 0.999), weight_decay=1e-6)
    amp = device.type == "cuda"
    t_train = 0.0
    for i in range(train_steps + 1):
        _sync(device)
        t0 = time.perf_counter()
        with torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=amp):
            loss = model.compute_loss(batch, torch.Generator().manual_seed(i))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        _sync(device)
        if i >= 1:
            t_train += time.perf_counter() - t0
    q = statistics.quantiles(times, n=10) if len(times) >= 2 else [times[0]] * 9
    return {
        "params_m": n_params / 1e6,
        "infer_ms_median": 1000 * statistics.median(times),
        "infer_ms_p90": 1000 * q[8],
        "train_samples_s": train_batch * train_steps / t_train,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["small", "paper"])
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads on CPU (default torch's)")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--train-steps", type=int, default=3)
    ap.add_argument("--cpu-train-batch", type=int, default=8)
    ap.add_argument("--gpu-train-batch", type=int, default=64)
    ap.add_argument("--cpu-only", action="store_true")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    devices = [torch.device("cpu")]
    if torch.cuda.is_available() and not args.cpu_only:
        devices.append(torch.device("cuda"))
    print(f"torch {torch.__version__}, {os.cpu_count()} CPUs, {torch.get_num_threads()} intra-op threads, "
          f"load average {os.getloadavg()[0]:.1f}")
    for device in devices:
        name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
        batch = args.gpu_train_batch if device.type == "cuda" else args.cpu_train_batch
        for preset in args.presets:
            r = bench(preset, device, args.runs, batch, args.train_steps)
            print(f"{name:>24} {preset:>6} ({r['params_m']:.1f} M params): inference {r['infer_ms_median']:.0f} ms "
                  f"median, {r['infer_ms_p90']:.0f} ms p90 (DDIM 16, batch 1, To 2, 1 cam 224x224); "
                  f"training {r['train_samples_s']:.1f} samples/s (batch {batch})")


if __name__ == "__main__":
    main()
