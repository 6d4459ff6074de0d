"""``policy_evaluation``: the latest trained checkpoint deployed closed-loop on the simulated arms."""

from pathlib import Path

from dagster import AssetExecutionContext, Config, Failure, MaterializeResult, MetadataValue, asset
from pydantic import Field

from pipelines.assets.training import trained_checkpoint
from pipelines.defaults import library_default
from pipelines.metadata import picture, relative_path, rows_table
from pipelines.resources import UmiData

_ROLLOUT = "deploy.evaluation:RolloutConfig"


class EvaluationConfig(Config):  # type: ignore[misc]
    """The asset's settings; the rollout's default to :class:`deploy.evaluation.RolloutConfig`'s."""

    checkpoint: str = Field("default", description="Checkpoint folder under $UMI_DATA/checkpoints/ ('scripted': "
                                                   "the scripted policy instead).")
    task: str = Field(default_factory=library_default(_ROLLOUT, "task"),
                      description="cup_arrangement, dynamic_toss or box_lift (two arms).")
    robots: list[str] = Field(default_factory=library_default("umi_ops.episodes.stage:FilterConfig", "robots"),
                              description="Simulated arms to deploy on, the same checkpoint (default: every one).")
    episodes: int = Field(5, description="Seeded episodes per robot.")
    latency_matching: bool = Field(default_factory=library_default(_ROLLOUT, "latency_matching"),
                                   description="False: the ablation without latency matching.")
    seed: int = Field(default_factory=library_default(_ROLLOUT, "seed"),
                      description="Seed of the episodes' initial states.")
    videos: int = Field(1, description="Episodes filmed per robot.")


@asset(group_name="evaluation", deps=[trained_checkpoint])
def policy_evaluation(context: AssetExecutionContext, config: EvaluationConfig, umi: UmiData) -> MaterializeResult:
    """Run the checkpoint on every configured robot through the latency-matched controller; results.parquet,
    rollout videos and joint-velocity plots in ``$UMI_DATA/artifacts/policy_evaluation/<checkpoint>/``, the
    success table as metadata."""
    from deploy.evaluation import evaluate_policy, success_rows, success_table

    root = Path(umi.path)
    policy = "scripted" if config.checkpoint == "scripted" else str(root / "checkpoints" / config.checkpoint)
    if policy != "scripted" and not (Path(policy) / "config.json").exists():
        raise Failure(description=f"{policy}: no checkpoint; materialize trained_checkpoint (or `umi train`) first")
    out = root / "artifacts" / "policy_evaluation" / config.checkpoint

    def progress(robot: str, e: int, row: dict[str, object]) -> None:
        context.log.info(f"{robot} episode {e}: {'success' if row['success'] else 'failure'} ({row['detail']})")

    try:
        results = evaluate_policy(policy, list(config.robots), config.task, config.episodes, out, root=root,
                                  latency_matching=config.latency_matching, seed=config.seed, videos=config.videos,
                                  progress=progress)
    except (ValueError, FileNotFoundError) as e:
        raise Failure(description=f"evaluating {policy} failed: {e}") from None
    rows = [r.row for r in results]
    rates = {f"success/{robot}": sum(r["success"] for r in rows if r["robot"] == robot)
             / max(1, sum(r["robot"] == robot for r in rows)) for robot in config.robots}
    table = success_table(rows)
    context.log.info("\n" + table)
    return MaterializeResult(metadata={
        "path": MetadataValue.path(relative_path(out, root)), "episodes": len(rows), **rates,
        "success_table": rows_table(success_rows(rows)),
        "episodes_table": rows_table([{
            "robot": r["robot"], "episode": int(r["episode"]), "success": bool(r["success"]),
            "latency_matching": bool(r["latency_matching"]), "detail": str(r["detail"]),
        } for r in rows]),
        **{k: v for robot in config.robots
           for k, v in picture(f"joint_velocity_{robot}", out / f"joint_velocity_{robot}.png", root).items()},
    })
