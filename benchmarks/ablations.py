"""The paper's ablations with the learned policy, on the CPU recipe: relative vs absolute end-effector actions
(UMI's action-representation table), and latency matching on vs off at deployment.

Trains (or reuses, resumable) the recipe's policy with ``--action-repr`` relative and absolute on the same
dataset, demonstrations, steps and seed, then deploys each closed loop on ``--episodes`` held-out seeds per
robot: relative with latency matching, relative without it, absolute with it.

    .venv/bin/python benchmarks/ablations.py --dataset $UMI_DATA/artifacts/training_dataset/cup_recipe \\
        --steps 2000 --episodes 10 [--relative-checkpoint DIR]

``--relative-checkpoint``: a relative checkpoint trained with the same settings already (e.g. the learning
curve's ``demos_all``), used instead of training one. Writes ``OUT/ablations.parquet`` and prints the table.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import torch
from learning_curve import evaluate, recipe_config  # benchmarks/learning_curve.py (run as a script)

from umi_ops.artifacts import write_table_atomic
from umi_ops.policy.train import train

OUT = Path(__file__).parent / "out" / "ablations"
#: (row name, action representation, latency matching)
ARMS = (("absolute actions, latency matching", "absolute", True),
        ("relative actions, latency matching", "relative", True),
        ("relative actions, no latency matching", "relative", False))


def wait_until_trained(ckpt: Path, steps: int, every_s: float = 60.0) -> None:
    """Block until the checkpoint in ``ckpt`` is the one of step ``steps`` (another process may be training it)."""
    while True:
        cfg = ckpt / "config.json"
        step = json.loads(cfg.read_text()).get("step", 0) if cfg.is_file() else 0
        if step >= steps:
            return
        print(f"waiting for {ckpt} to reach step {steps} (at {step})", flush=True)
        time.sleep(every_s)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=1000, help="first seed of the held-out deployments")
    ap.add_argument("--robots", nargs="+", default=["ur5e"])
    ap.add_argument("--train-seed", type=int, default=42)
    ap.add_argument("--relative-checkpoint", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    root = Path(os.environ["UMI_DATA"]) if "UMI_DATA" in os.environ else None
    table = args.out / "ablations.parquet"
    rows: list[dict[str, Any]] = pq.read_table(table).to_pylist() if table.is_file() else []
    done = {(r["arm"], r["robot"]) for r in rows}
    ckpts: dict[str, Path] = {}
    for repr_ in ("relative", "absolute"):
        given = args.relative_checkpoint if repr_ == "relative" else None
        ckpts[repr_] = given or args.out / repr_
        if given is None:
            train(args.dataset, ckpts[repr_], recipe_config(args.steps, args.steps, 0, args.train_seed, repr_))
    for arm, repr_, matching in ARMS:
        for robot in args.robots:
            if (arm, robot) in done:
                continue
            wait_until_trained(ckpts[repr_], args.steps)
            ev = evaluate(ckpts[repr_], robot, args.episodes, args.seed, root, latency_matching=matching)
            rows.append({"arm": arm, "action_repr": repr_, "latency_matching": matching, "robot": robot,
                         "checkpoint": str(ckpts[repr_]), **ev})
            write_table_atomic(pa.Table.from_pylist(rows), table)
            print(f"{arm:40s} {robot:6s}: {ev['success']}/{ev['episodes']}", flush=True)
    print(f"wrote {table}")


if __name__ == "__main__":
    main()
