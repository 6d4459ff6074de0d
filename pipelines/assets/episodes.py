"""``filtered_episodes``: per scene, episodes and steps, and kinematic feasibility per robot model."""

from collections.abc import Iterator

import pyarrow as pa
from dagster import AssetCheckResult, AssetExecutionContext, Config, Output, asset
from pydantic import Field

from pipelines import checks
from pipelines.defaults import library_default
from pipelines.metadata import markdown_counts, picture, rows_table, table_metadata
from pipelines.partitions import CRITICAL_PATH, scenes_partitions
from pipelines.resources import UmiData

_CUT, _FILTER, _FEASIBILITY = ("umi_ops.episodes.cut:EpisodeConfig", "umi_ops.episodes.stage:FilterConfig",
                                "umi_ops.kinematics.feasibility:FeasibilityConfig")


class EpisodesConfig(Config):  # type: ignore[misc]
    """The asset's settings; defaults are the library's (:class:`~umi_ops.episodes.cut.EpisodeConfig`,
    :class:`~umi_ops.episodes.stage.FilterConfig`, :class:`~umi_ops.kinematics.FeasibilityConfig`)."""

    freq_hz: float = Field(default_factory=library_default(_CUT, "freq_hz"),
                           description="Step rate of the episodes (UMI: 10-20 Hz).")
    min_duration_s: float = Field(default_factory=library_default(_CUT, "min_duration_s"),
                                  description="Shorter pieces are rejected.")
    max_gap_s: float = Field(default_factory=library_default(_CUT, "max_gap_s"),
                             description="Unusable stretches longer than this split an episode.")
    robots: list[str] = Field(default_factory=library_default(_FILTER, "robots"),
                              description="Robot models to check feasibility for.")
    speed: float = Field(default_factory=library_default(_FEASIBILITY, "speed"),
                         description="Execution speed as a fraction of the demo's (robots.yaml may set it).")


@asset(partitions_def=scenes_partitions, group_name="episodes", io_manager_key="parquet_io", op_tags=CRITICAL_PATH,
       check_specs=checks.specs("filtered_episodes"))
def filtered_episodes(
    context: AssetExecutionContext, config: EpisodesConfig, umi: UmiData, video_timestamps: dict[str, pa.Table],
    gripper_calibration: dict[str, pa.Table], localized_trajectories: dict[str, pa.Table],
) -> Iterator[Output[dict[str, pa.Table]] | AssetCheckResult]:
    """Demos cut into episodes and steps; each valid episode checked per robot model for reach, joint
    limits, self/table collision and joint speed (``feasible_<robot>``), every rejection with its reason."""
    from umi_ops.episodes.cut import EpisodeConfig
    from umi_ops.episodes.pictures import episodes_picture
    from umi_ops.episodes.stage import FilterConfig, filter_scene
    from umi_ops.kinematics import FeasibilityConfig

    scene = context.partition_key
    cfg = FilterConfig(
        cut=EpisodeConfig(freq_hz=config.freq_hz, min_duration_s=config.min_duration_s, max_gap_s=config.max_gap_s),
        robots=tuple(config.robots), feasibility=FeasibilityConfig(speed=config.speed))
    out = filter_scene(scene, umi.scene_dir(scene), video_timestamps["videos"], localized_trajectories["trajectories"],
                       gripper_calibration["widths"], cfg,
                       progress=lambda d, n: context.log.info(f"{scene}: feasibility of {d}/{n} valid episodes"),
                       localization=localized_trajectories["localization"],
                       calibrations=gripper_calibration["gripper_calibrations"])
    eps = out["episodes"].to_pylist()
    for e in eps:
        if not e["valid"]:
            context.log.warning(f"{e['episode_id']}: rejected: {e['reject_reason']}")
        for r in cfg.robots:
            if e.get(f"feasible_{r}") is False:
                context.log.warning(f"{e['episode_id']}: not feasible for {r}: {e[f'infeasible_reason_{r}']}")
    valid = [e for e in eps if e["valid"]]
    facts = [("episodes", str(len(eps))), ("valid", str(len(valid))),
             ("valid seconds", f"{sum(e['duration_s'] for e in valid):.1f}")]
    facts += [(f"feasible for {r}", str(sum(bool(e[f"feasible_{r}"]) for e in valid))) for r in cfg.robots]
    picture_path = episodes_picture(scene, out, localized_trajectories["trajectories"],
                               umi.path / "artifacts" / "pictures" / f"{scene}_episodes.png")
    yield Output(out, metadata={
        **table_metadata("episodes", out["episodes"]),
        **table_metadata("steps", out["steps"]),
        **table_metadata("feasibility", out["feasibility"]),
        "dagster/row_count": out["episodes"].num_rows,
        "valid_episodes": len(valid),
        "summary": markdown_counts(f"scene {scene}: episodes", facts, ("fact", "value")),
        "scene": scene,
        "episodes": rows_table([{
            "episode_id": e["episode_id"], "valid": bool(e["valid"]), "seconds": round(float(e["duration_s"]), 2),
            "steps": int(e["n_steps"]),
            **{f"feasible_{r}": bool(e.get(f"feasible_{r}")) for r in cfg.robots},
            "reason": e["reject_reason"] or "; ".join(
                f"{r}: {e[f'infeasible_reason_{r}']}" for r in cfg.robots if e.get(f"infeasible_reason_{r}")),
        } for e in eps]),
        **picture("preview", picture_path, umi.path),
    })
    yield from checks.results("filtered_episodes", scene, video_timestamps=video_timestamps, filtered_episodes=out)
