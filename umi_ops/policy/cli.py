"""``umi train``: train a Diffusion Policy on an exported training dataset (register with
``app.command("train")(train_command)``). Works under ``torchrun`` too (one process per GPU/CPU rank)."""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from umi_ops.policy.config import TrainConfig

if TYPE_CHECKING:
    from umi_ops.policy.train import TrainResult

__all__ = ["AFTER_TRAIN", "train_command"]

#: Called on rank 0 after a finished ``umi train`` with the result and the loss-curve picture (the pipeline layer
#: adds one that records the checkpoint in Dagster; this layer does not know Dagster).
AFTER_TRAIN: list[Callable[[TrainResult, Path], None]] = []


def train_command(
    dataset: Annotated[Path, typer.Option("--dataset", help="Training dataset folder (with replay_buffer.zarr).")],
    out: Annotated[Path, typer.Option("--out", help="Checkpoint folder; an existing run there is resumed.")],
    preset: Annotated[str, typer.Option(help="Model size: cpu (2-core CPU recipe, 128x128 images), small, or paper (ResNet-18, U-Net 256/512/1024).")] = TrainConfig.preset,
    max_steps: Annotated[int, typer.Option(help="Optimizer steps.")] = TrainConfig.max_steps,
    action_repr: Annotated[str, typer.Option(help="Action representation: relative, delta or absolute.")] = TrainConfig.action_repr,
    batch_size: Annotated[int, typer.Option(help="Samples per step and process.")] = TrainConfig.batch_size,
    lr: Annotated[float, typer.Option(help="AdamW learning rate (pretrained encoders train at 0.1x).")] = TrainConfig.lr,
    warmup_steps: Annotated[int, typer.Option(help="Linear warm-up steps before the cosine decay.")] = TrainConfig.warmup_steps,
    val_every: Annotated[int, typer.Option(help="Validate on the held-out episodes every N steps.")] = TrainConfig.val_every,
    checkpoint_every: Annotated[int, typer.Option(help="Write the checkpoint every N steps.")] = TrainConfig.checkpoint_every,
    val_fraction: Annotated[float, typer.Option(help="Fraction of the episodes held out for validation.")] = TrainConfig.val_fraction,
    action_horizon: Annotated[int, typer.Option(help="Predicted action steps Ta.")] = TrainConfig.action_horizon,
    n_action_steps: Annotated[int, typer.Option(help="Executed action steps of each prediction.")] = TrainConfig.n_action_steps,
    obs_horizon: Annotated[int, typer.Option(help="Observation steps To (images and proprioception).")] = TrainConfig.obs_horizon,
    encoder: Annotated[str | None, typer.Option(help="Image encoder: resnet18_gn or clip_vit_b16.")] = None,
    encoder_weights: Annotated[
        Path | None, typer.Option(help="Local .safetensors of pretrained encoder weights (nothing is downloaded).")
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the model, the split, the batches and the noise.")] = TrainConfig.seed,
    num_workers: Annotated[int, typer.Option(help="DataLoader worker processes.")] = TrainConfig.num_workers,
    snapshot_every: Annotated[int, typer.Option(help="Also keep the checkpoint of every N-th step in "
                                                "OUT/snapshots/step_<N>/ (0: none; for learning curves).")] = TrainConfig.snapshot_every,
    noise_samples: Annotated[int | None, typer.Option(
        min=1, help="Noisy copies of each action per step on one image encoding (default: the preset's).")] = None,
    policy_override: Annotated[list[str] | None, typer.Option(
        "--policy-override", metavar="FIELD=JSON",
        help='A model field over the preset\'s, e.g. unet_channels="[64,128,256]" or crop_ratio=1.0 (repeatable).',
    )] = None,
    device: Annotated[str | None, typer.Option(help="cpu, cuda or cuda:N (default: cuda when available).")] = None,
    progress: Annotated[bool, typer.Option(help="Show the progress bar.")] = True,
) -> None:
    """Train a Diffusion Policy; writes model.safetensors, config.json and train_state.safetensors to --out."""
    from umi_ops.policy.train import train

    overrides: dict[str, object] = {}
    for item in policy_override or []:
        field_name, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError("expected FIELD=JSON")
            overrides[field_name.strip()] = json.loads(value)
        except ValueError as e:
            typer.echo(f"error: --policy-override {item!r}: {e}", err=True)
            raise typer.Exit(2) from None
    if encoder is not None:
        overrides["encoder"] = encoder
    if encoder_weights is not None:
        overrides["encoder_weights"] = str(encoder_weights)
    if noise_samples is not None:
        overrides["noise_samples"] = noise_samples
    try:
        cfg = TrainConfig(
            preset=preset, action_repr=action_repr, batch_size=batch_size, lr=lr, warmup_steps=warmup_steps,
            val_every=val_every, checkpoint_every=checkpoint_every, val_fraction=val_fraction,
            action_horizon=action_horizon, n_action_steps=n_action_steps, obs_horizon=obs_horizon, seed=seed,
            num_workers=num_workers, device=device, policy_overrides=overrides, snapshot_every=snapshot_every,
            max_steps=max_steps,
        )
        res = train(dataset, out, cfg, progress=progress)
    except (ValueError, FileNotFoundError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    rank = int(os.environ.get("RANK", "0"))
    if res.world_size > 1:  # every process says what it holds; _agreed_digest has already checked they agree
        typer.echo(f"rank {rank} of {res.world_size}: {res.step} steps, parameters sha256 {res.param_digest} "
                   f"(the same on every process)")
    if rank != 0:
        return
    from umi_ops.policy.pictures import training_picture

    last = res.val or {}
    spread = {k: last[f"{k}_spread"] for k in ("pos_mm", "rot_deg", "width_mm") if f"{k}_spread" in last}
    picture = training_picture(res.out_dir / "loss_curve.png", res.loss_history, res.val_history, spread,
                               title=f"{res.out_dir.name}: {preset}, {action_repr}, {res.step} steps")
    resumed = f" (resumed from step {res.resumed_from})" if res.resumed_from is not None else ""
    typer.echo(f"trained {res.step} steps{resumed} in {res.wall_s:.0f} s, {res.samples_per_s:.1f} samples/s; "
               f"final loss {res.final_loss:.4f}; checkpoint {res.out_dir} (loss curve {picture})")
    if res.val is not None:
        v = res.val
        typer.echo(f"validation ({res.n_val_episodes} held-out episodes): loss {v['val_loss']:.4f}, action error "
                   f"{v['pos_mm']:.1f} mm, {v['rot_deg']:.2f} deg, width {v['width_mm']:.1f} mm "
                   f"(executed {v['pos_mm_exec']:.1f} mm, {v['rot_deg_exec']:.2f} deg; the demonstrations' spread "
                   f"about their mean action: {v['pos_mm_spread']:.1f} mm, {v['rot_deg_spread']:.2f} deg)")
    for hook in AFTER_TRAIN:
        hook(res, picture)
