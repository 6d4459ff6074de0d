"""``training_dataset`` (not partitioned): the catalog's selected episodes as model-ready exports."""

from pathlib import Path

from dagster import (
    AssetExecutionContext,
    AutomationCondition,
    Config,
    Failure,
    MaterializeResult,
    MetadataValue,
    asset,
)
from pydantic import Field

from pipelines.assets.catalog import episode_catalog
from pipelines.defaults import library_default
from pipelines.metadata import markdown_counts, relative_path
from pipelines.resources import UmiData

_BUILD = "umi_ops.datasets.config:DatasetConfig"


class DatasetConfig(Config):  # type: ignore[misc]
    """The asset's settings; the build's default to :class:`umi_ops.datasets.DatasetConfig`'s."""

    name: str = Field("default", description="Folder under $UMI_DATA/artifacts/training_dataset/.")
    scenes: list[str] = Field([], description="Scenes to take episodes from (empty: every scene).")
    where: str = Field("", description="Extra SQL condition on the catalog's episodes view, e.g. 'feasible_ur5e'.")
    image_size: int = Field(default_factory=library_default(_BUILD, "image_width"),
                            description="Square policy image size (raw fisheye, no undistortion).")
    mirror_swap: bool = Field(default_factory=library_default(_BUILD, "mirror_swap"),
                              description="UMI's digital mirror reflection of the side-mirror regions.")
    task: str | None = Field(None, description="Task text stored with the episodes (default: the scenes' own, from each "
                                      "scene's manifest.yaml or virtual task; else the scene names).")


@asset(group_name="dataset", deps=[episode_catalog], automation_condition=AutomationCondition.eager())
def training_dataset(context: AssetExecutionContext, config: DatasetConfig, umi: UmiData) -> MaterializeResult:
    """The selected scenes' valid episodes (SQL filter over the catalog) as a UMI zarr replay buffer and a
    LeRobot v3 dataset: 224x224 raw fisheye images, low-dimensional streams, normalization statistics."""
    from umi_ops.catalog import select_episodes
    from umi_ops.datasets import DatasetConfig as BuildConfig
    from umi_ops.datasets import build_dataset
    from umi_ops.scenes import dataset_task, virtual_room_seed

    sel = select_episodes(umi.path, scenes=config.scenes, where=config.where)
    context.log.info(f"{sel.episodes.num_rows} episodes selected ({sel.sql})")
    if not sel.episodes.num_rows:
        raise Failure(description=f"no valid episode matches the selection: {sel.sql}; "
                                  "see `umi sql \"SELECT scene, valid, reject_reason FROM episodes\"`")
    out_dir = Path(umi.path) / "artifacts" / "training_dataset" / config.name
    scenes = sel.episodes.column("scene").to_pylist()
    try:
        room = virtual_room_seed(umi.path, scenes)
    except ValueError as e:
        context.log.warning(f"{e}: the dataset records no room; a simulated deployment must be given one")
        room = None
    build = BuildConfig(image_width=config.image_size, image_height=config.image_size, mirror_swap=config.mirror_swap,
                        task=config.task or dataset_task(Path(umi.path), scenes), scene_seed=room)
    info = build_dataset(sel.episodes, sel.steps, sel.videos, out_dir, build,
                         progress=lambda d, n: context.log.info(f"dataset: {d}/{n} episodes"))
    per_scene: dict[str, int] = {}
    for s in sel.episodes.column("scene").to_pylist():
        per_scene[s] = per_scene.get(s, 0) + 1
    return MaterializeResult(metadata={
        "path": MetadataValue.path(relative_path(out_dir, Path(umi.path))),
        "selection": MetadataValue.text(sel.sql),
        "episodes": info.n_episodes, "frames": info.n_frames, "fps": info.fps,
        "summary": markdown_counts("episodes per scene", [(s, str(n)) for s, n in sorted(per_scene.items())],
                                   ("scene", "episodes")),
    })
