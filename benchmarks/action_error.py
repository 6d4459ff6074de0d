"""A checkpoint's action error on its own training episodes beside its validation episodes: does it underfit?

Predicts the action chunk of every ``--every``-th sample (DDIM from the checkpoint's noise, the centre crop) and
prints per split the mean position error over the horizon, over the executed steps, and at the step where the
demonstration closes its fingers (for chunks in which it does), and the width error. Training error close to the
validation error: the model underfits (train longer, or a larger model); far below it: it overfits (more data).

    .venv/bin/python benchmarks/action_error.py --checkpoint $UMI_DATA/checkpoints/cup_recipe
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import torch

from umi_ops.policy.checkpoint import load_policy, read_checkpoint_config
from umi_ops.policy.data import PolicyDataConfig, PolicyDataset


def split_errors(model: torch.nn.Module, ds: PolicyDataset, every: int, executed: int, batch: int = 64
                 ) -> dict[str, float]:
    idx = np.arange(0, len(ds), every)
    pred, gt = [], []
    for a in range(0, len(idx), batch):
        b = [ds[int(i)] for i in idx[a:a + batch]]
        obs = {"images": torch.stack([x["images"] for x in b]), "lowdim": torch.stack([x["lowdim"] for x in b])}
        pred.append(model.predict_action(obs, generator=torch.Generator().manual_seed(0)).numpy())
        gt.append(torch.stack([x["action"] for x in b]).numpy())
    P, G = np.concatenate(pred), np.concatenate(gt)
    err = np.linalg.norm(P[..., :3] - G[..., :3], axis=-1) * 1000  # (n, Ta) mm (single gripper: the first)
    closing = (G[:, 0, 9] - G[:, :, 9].min(1)) > 0.01
    at_close = [err[k, int(np.argmax(G[k, :, 9] < G[k, 0, 9] - 0.01))] for k in np.flatnonzero(closing)]
    return {"samples": float(len(P)), "pos_mm": float(err.mean()), "pos_mm_exec": float(err[:, :executed].mean()),
            "pos_mm_at_close": float(np.mean(at_close)) if at_close else float("nan"),
            "width_mm": float(np.abs(P[..., 9] - G[..., 9]).mean() * 1000)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--every", type=int, default=2, help="every N-th sample")
    ap.add_argument("--episodes", type=int, default=6, help="the first N episodes of each split")
    args = ap.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    doc = read_checkpoint_config(args.checkpoint)
    d = doc["data"]
    cfg = PolicyDataConfig(obs_horizon=d["obs_horizon"], action_horizon=d["action_horizon"],
                           down_sample_steps=d["down_sample_steps"], action_repr=d["action_repr"],
                           include_wrt_start=d["include_wrt_start"])
    model = load_policy(args.checkpoint)
    n_exec = int(doc["policy"]["n_action_steps"])
    print(f"{args.checkpoint} (step {doc.get('step')}), dataset {d['dataset']}")
    for name in ("train", "val"):
        eps = d[f"{name}_episodes"][:args.episodes]
        if not eps:
            print(f"{name:5s}: no episodes")
            continue
        e = split_errors(model, PolicyDataset(d["dataset"], cfg, episodes=eps), args.every, n_exec)
        print(f"{name:5s}: {len(eps)} episodes, {e['samples']:.0f} samples: position error {e['pos_mm']:.1f} mm over "
              f"the horizon, {e['pos_mm_exec']:.1f} mm over the {n_exec} executed steps, {e['pos_mm_at_close']:.1f} mm "
              f"where the demo closes its fingers; width {e['width_mm']:.1f} mm")


if __name__ == "__main__":
    main()
