"""``trained_checkpoint``: a Diffusion Policy trained on ``training_dataset``. Not auto-materialized:
training is a deliberate act (the UI's Materialize button, or ``umi train`` outside Dagster)."""

from pathlib import Path
from typing import TYPE_CHECKING, Any

from dagster import AssetExecutionContext, Config, Failure, MaterializeResult, MetadataValue, asset
from pydantic import Field

from pipelines.assets.dataset import training_dataset
from pipelines.metadata import markdown_counts, picture, relative_path
from pipelines.resources import UmiData
from umi_ops.policy.config import TrainConfig

if TYPE_CHECKING:
    from umi_ops.policy.train import TrainResult


class TrainingConfig(Config):  # type: ignore[misc]
    """The asset's settings; the training ones default to :class:`~umi_ops.policy.config.TrainConfig`'s."""

    dataset: str = Field("default", description="training_dataset folder name to train on.")
    name: str = Field("default", description="Checkpoint folder under $UMI_DATA/checkpoints/.")
    preset: str = Field(TrainConfig.preset, description="cpu, small, or paper (ResNet-18, U-Net 256/512/1024).")
    max_steps: int = Field(TrainConfig.max_steps, description="Optimizer steps (a re-run resumes from the last "
                                                              "checkpoint).")
    batch_size: int = Field(TrainConfig.batch_size, description="Samples per step (per process under torchrun).")
    action_repr: str = Field(TrainConfig.action_repr, description="relative (UMI), delta or absolute.")
    val_fraction: float = Field(TrainConfig.val_fraction, description="Share of the episodes held out for "
                                                                      "validation.")
    seed: int = Field(TrainConfig.seed, description="Seed of the split, initialization and noise.")


@asset(group_name="training", deps=[training_dataset])
def trained_checkpoint(context: AssetExecutionContext, config: TrainingConfig, umi: UmiData) -> MaterializeResult:
    """Train (or resume) a Diffusion Policy on the training dataset; safetensors + JSON config in
    ``$UMI_DATA/checkpoints/<name>/``, a loss-curve picture and the validation figures as metadata."""
    from umi_ops.policy.pictures import training_picture
    from umi_ops.policy.train import train

    ds = Path(umi.path) / "artifacts" / "training_dataset" / config.dataset
    if not (ds / "replay_buffer.zarr").exists():
        raise Failure(description=f"{ds}: no training dataset; materialize training_dataset (or `umi dataset`) first")
    out = Path(umi.path) / "checkpoints" / config.name
    cfg = TrainConfig(preset=config.preset, max_steps=config.max_steps, batch_size=config.batch_size,
                      action_repr=config.action_repr, val_fraction=config.val_fraction, seed=config.seed,
                      val_every=max(1, min(500, config.max_steps // 4)), checkpoint_every=max(1, min(500, config.max_steps // 4)))
    every = max(1, config.max_steps // 20)

    def on_step(step: int, loss: float) -> None:
        if step % every == 0:
            context.log.info(f"step {step}/{config.max_steps}: loss {loss:.4f}")

    try:
        res = train(ds, out, cfg, progress=False, on_step=on_step)
    except (ValueError, FileNotFoundError) as e:
        raise Failure(description=f"training on {ds} failed: {e}") from None
    spread = _spread(res)
    picture_path = training_picture(Path(umi.path) / "artifacts" / "pictures" / f"checkpoint_{config.name}.png",
                                    res.loss_history, res.val_history, spread,
                                    title=f"{config.name}: {config.preset}, {config.action_repr}, {res.step} steps")
    return MaterializeResult(metadata=checkpoint_metadata(res, picture_path, Path(umi.path)))


def _spread(res: "TrainResult") -> dict[str, float]:
    last = res.val or {}
    return {k: last[f"{k}_spread"] for k in ("pos_mm", "rot_deg", "width_mm") if f"{k}_spread" in last}


def checkpoint_metadata(res: "TrainResult", picture_path: Path, root: Path) -> dict[str, Any]:
    """What the UI shows of a checkpoint: where it is, steps, speed, the validation figures, the loss curve."""
    last, spread = res.val or {}, _spread(res)
    rows = [(k, f"{last[k]:.2f}", f"{spread[k]:.2f}" if k in spread else "") for k in ("pos_mm", "rot_deg", "width_mm")
            if k in last]
    return {
        "name": res.out_dir.name,
        "path": MetadataValue.path(relative_path(res.out_dir, root)),
        "step": res.step, "resumed_from": res.resumed_from if res.resumed_from is not None else -1,
        "samples_per_s": res.samples_per_s, "train_episodes": res.n_train_episodes, "val_episodes": res.n_val_episodes,
        "final_loss": float(res.final_loss),
        **{f"val/{k}": float(v) for k, v in last.items()},
        "validation": markdown_counts("validation action error vs the demonstrations' spread", rows,
                                      ("error", "policy", "spread")),
        **picture("preview", picture_path, root),
    }


def record_trained_checkpoint(res: "TrainResult", picture_path: Path, root: Path) -> bool:
    """Record a checkpoint trained outside a Dagster run (``umi train``, ``make demo``) as a materialization of
    ``trained_checkpoint`` with the asset's own metadata, so the UI shows it and its loss curve. Only for a
    checkpoint under ``$UMI_DATA/checkpoints/`` (the asset's place); False otherwise."""
    from dagster import AssetMaterialization

    from pipelines.run import instance_for

    if res.out_dir.resolve().parent != (Path(root) / "checkpoints").resolve():
        return False
    instance_for(root).report_runless_asset_event(AssetMaterialization(
        asset_key=trained_checkpoint.key, description=f"trained by umi train into checkpoints/{res.out_dir.name}",
        metadata=checkpoint_metadata(res, picture_path, Path(root))))
    return True
