"""The learning curve of the CPU recipe: closed-loop success on held-out seeds against (a) the number of
demonstrations and (b) the training samples seen, with the validation action error beside the
demonstrations' spread at each point.

For each demonstration count N (the first N training episodes of the recipe's dataset; the validation
episodes are the same for every N) it trains the recipe's policy (``cpu`` preset) with snapshots every
``--snapshot-every`` steps, then deploys every snapshot on each robot for ``--episodes`` seeded episodes
from ``--seed`` (a seed range the demonstrations never used). Everything is resumable: a finished training
is reused, a training cut short resumes, an evaluated snapshot is not evaluated again.

    .venv/bin/python benchmarks/learning_curve.py --dataset $UMI_DATA/artifacts/training_dataset/cup_recipe \\
        --demos 16 32 0 --steps 4000 --snapshot-every 1000 --episodes 10 \
        --recipe-checkpoint $UMI_DATA/checkpoints/cup_recipe

``--demos 0`` means every training episode. Writes ``OUT/learning_curve.parquet`` (one row per demos,
snapshot and robot) and ``OUT/learning_curve.png``, and prints the table.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import torch

from deploy.evaluation import RolloutConfig, latency_for, run_evaluation
from deploy.learned import LearnedRunner
from umi_ops.artifacts import write_table_atomic
from umi_ops.policy.train import TrainConfig, train

OUT = Path(__file__).parent / "out" / "learning_curve"


def recipe_config(steps: int, snapshot_every: int, demos: int, seed: int, action_repr: str = "relative") -> TrainConfig:
    """The training settings of ``make policy`` (the Makefile's ``umi train`` line)."""
    return TrainConfig(preset="cpu", max_steps=steps, batch_size=32, lr=1e-3, warmup_steps=200, val_every=snapshot_every,
                       checkpoint_every=100, val_fraction=0.1, snapshot_every=snapshot_every, seed=seed,
                       train_episodes_limit=demos or None, policy_overrides={"noise_samples": 4},
                       action_repr=action_repr)


def evaluate(ckpt: Path, robot: str, episodes: int, seed: int, root: Path | None,
             latency_matching: bool = True) -> dict[str, Any]:
    """``episodes`` seeded closed-loop episodes of the checkpoint on ``robot``: successes and each one's detail."""
    runner = LearnedRunner(ckpt)
    cfg = RolloutConfig(task="cup_arrangement", robot=robot, policy=str(ckpt), seed=seed,
                        latency_matching=latency_matching)
    res = run_evaluation(cfg, episodes, [latency_for(robot, root)], runner)
    return {"success": sum(bool(r.row["success"]) for r in res), "episodes": len(res),
            "details": json.dumps([r.row["detail"] for r in res])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--demos", type=int, nargs="+", default=[16, 32, 0])
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--snapshot-every", type=int, default=1000)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=1000, help="first seed of the held-out deployments")
    ap.add_argument("--robots", nargs="+", default=["ur5e", "franka"])
    ap.add_argument("--train-seed", type=int, default=42)
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--recipe-checkpoint", type=Path, default=None,
                    help="for --demos 0: the checkpoint of make policy (trained with the same settings and snapshots)")
    args = ap.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    root = Path(os.environ["UMI_DATA"]) if "UMI_DATA" in os.environ else None
    table = args.out / "learning_curve.parquet"
    rows: list[dict[str, Any]] = pq.read_table(table).to_pylist() if table.is_file() else []
    done = {(r["demos"], r["step"], r["robot"]) for r in rows}
    for demos in args.demos:
        ckpt = args.recipe_checkpoint if demos == 0 and args.recipe_checkpoint else args.out / f"demos_{demos or 'all'}"
        res = train(args.dataset, ckpt, recipe_config(args.steps, args.snapshot_every, demos, args.train_seed))
        val = {int(v["step"]): v for v in res.val_history}
        for snap in sorted((ckpt / "snapshots").glob("step_*")):
            step = int(snap.name.split("_")[1])
            for robot in args.robots:
                if (demos, step, robot) in done:
                    continue
                ev = evaluate(snap, robot, args.episodes, args.seed, root)
                v = val.get(step, {})
                rows.append({"demos": demos, "train_episodes": res.n_train_episodes, "step": step,
                             "samples_seen": step * 32, "robot": robot, **ev,
                             "val_pos_mm": v.get("pos_mm"), "val_rot_deg": v.get("rot_deg"),
                             "spread_pos_mm": v.get("pos_mm_spread"), "spread_rot_deg": v.get("rot_deg_spread")})
                write_table_atomic(pa.Table.from_pylist(rows), table)
                print(f"demos {res.n_train_episodes:3d} step {step:6d} {robot:6s}: {ev['success']}/{ev['episodes']} "
                      f"(val {v.get('pos_mm', float('nan')):.1f} mm / {v.get('rot_deg', float('nan')):.1f} deg, spread "
                      f"{v.get('pos_mm_spread', float('nan')):.1f} mm / {v.get('rot_deg_spread', float('nan')):.1f} deg)",
                      flush=True)
    plot(rows, args.out / "learning_curve.png")
    print(f"wrote {table} and {args.out / 'learning_curve.png'}")


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for robot in sorted({r["robot"] for r in rows}):
        for n in sorted({r["train_episodes"] for r in rows}):
            sel = sorted((r for r in rows if r["robot"] == robot and r["train_episodes"] == n), key=lambda r: r["step"])
            a.plot([r["samples_seen"] for r in sel], [100 * r["success"] / r["episodes"] for r in sel], "o-",
                   label=f"{robot}, {n} demos")
        mine = [r for r in rows if r["robot"] == robot]
        # at the most training every demonstration count reached, so the points compare like with like
        common = min(max(r["step"] for r in mine if r["train_episodes"] == n) for n in {r["train_episodes"] for r in mine})
        at = {r["train_episodes"]: r for r in mine if r["step"] == common}
        ns = sorted(at)
        b.plot(ns, [100 * at[n]["success"] / at[n]["episodes"] for n in ns], "o-", label=f"{robot}, step {common}")
    a.set(xlabel="training samples seen", ylabel="closed-loop success (%)", ylim=(-5, 105),
          title="success vs training")
    b.set(xlabel="demonstrations", ylabel="closed-loop success (%)", ylim=(-5, 105),
          title="success vs demonstrations (at equal steps)")
    a.legend(fontsize=7)
    b.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
