"""Closed-loop overfit: train on a few demonstrations, deploy from those demonstrations' own initial states.

If a policy cannot redo the demos it was trained on, from the very states they started in, nothing else
will work: this separates a broken training/deployment chain from too little data. Takes the first
``--demos`` episodes of a training dataset built from a virtual scene, trains the recipe's policy on them
alone (no validation split), then runs one episode per demo on each robot with the cup and saucer where
that demo found them (from the scene's ground truth at the episode's first step) and the arm where the demo
started (its first TCP pose), through the latency-matched controller. Resumable (the training resumes; results are rewritten).

    .venv/bin/python benchmarks/overfit.py --dataset $UMI_DATA/artifacts/training_dataset/cup_recipe \\
        --demos 4 --steps 1500

Prints one line per episode and the success per robot; writes ``OUT/overfit.parquet``.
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

from deploy.evaluation import EpisodeStart, RolloutConfig, latency_for, run_episode
from deploy.learned import LearnedRunner
from deploy.replay import demo_episode, initial_objects, load_filtered_episodes, session_task
from umi_ops.artifacts import write_table_atomic
from umi_ops.policy.train import TrainConfig, train

OUT = Path(__file__).parent / "out" / "overfit"


def demo_starts(dataset: Path, root: Path, n: int) -> list[tuple[str, EpisodeStart]]:
    """(episode id, its start: objects, TCP pose and finger width at its first step) of the dataset's first ``n``
    episodes."""
    eps = pq.read_table(dataset / "episodes.parquet").to_pylist()[:n]
    steps_of = {scene: load_filtered_episodes(root, scene)[1] for scene in {str(e["scene"]) for e in eps}}
    out = []
    for e in eps:
        scene_dir = root / "sessions" / str(e["scene"])
        demo = demo_episode(steps_of[str(e["scene"])], str(e["episode_id"]))
        objs = initial_objects(scene_dir, demo.video_ids[0], demo.frame_idx[0], session_task(scene_dir).sim_task.object_names)
        out.append((demo.episode_id, EpisodeStart(objects=objs, start_poses=(demo.T_world_tcp[0, 0],),
                                                  start_widths=(float(demo.width[0, 0]),))))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--demos", type=int, default=4)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--robots", nargs="+", default=["ur5e", "franka"])
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--policy-override", action="append", default=[], metavar="FIELD=JSON",
                    help='a PolicyConfig field over the cpu preset, e.g. crop_ratio=1.0 or unet_channels="[64,128,256]"')
    ap.add_argument("--steps-per-inference", type=int, default=None, help="deployment (None: the checkpoint's)")
    args = ap.parse_args()
    overrides = {k: json.loads(v) for k, v in (o.split("=", 1) for o in args.policy_override)}
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    root = Path(os.environ.get("UMI_DATA", "umi_data"))
    starts = demo_starts(args.dataset, root, args.demos)
    ckpt = args.out / f"demos_{args.demos}"
    cfg = TrainConfig(preset="cpu", max_steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                      warmup_steps=min(200, args.steps // 5), val_fraction=0.0, val_every=args.steps,
                      checkpoint_every=250, train_episodes_limit=args.demos, policy_overrides=overrides)
    res = train(args.dataset, ckpt, cfg)
    print(f"trained {res.step} steps on {res.n_train_episodes} episodes ({res.n_train_samples} samples), "
          f"final loss {res.final_loss:.4f}", flush=True)
    runner = LearnedRunner(ckpt)
    rows: list[dict[str, Any]] = []
    for robot in args.robots:
        rc = RolloutConfig(task="cup_arrangement", robot=robot, policy=str(ckpt),
                           steps_per_inference=args.steps_per_inference)
        cal = latency_for(robot, root)
        for k, (eid, start) in enumerate(starts):
            r = run_episode(rc, k, [cal], runner, start=start)
            rows.append({"robot": robot, "episode_id": eid, "success": bool(r.row["success"]),
                         "detail": r.row["detail"], "stop_reason": r.row["stop_reason"]})
            print(f"{robot:6s} {eid}: {'ok  ' if r.row['success'] else 'FAIL'} {r.row['detail']}", flush=True)
        ok = sum(r["success"] for r in rows if r["robot"] == robot)
        print(f"{robot}: {ok}/{len(starts)} trained-on initial states succeeded", flush=True)
    write_table_atomic(pa.Table.from_pylist(rows), args.out / "overfit.parquet")


if __name__ == "__main__":
    main()
