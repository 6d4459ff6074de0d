"""Jobs: every per-scene asset of one partition; the catalog rebuild."""

from dagster import AssetSelection, define_asset_job

from pipelines.dask import dask_executor
from pipelines.queue import HEAVY_TAG

SCENE_ASSETS = AssetSelection.groups("ingest", "markers", "slam", "episodes")

scene_job = define_asset_job(
    "scene_job", selection=SCENE_ASSETS, description="Materialize every per-scene asset of one scene.",
)
scene_job_dask = define_asset_job(
    "scene_job_dask", selection=SCENE_ASSETS, executor_def=dask_executor,
    description="scene_job with each step a task on a Dask cluster (run config execution.config.scheduler: the "
                "scheduler's address; a local cluster when none is given). `umi run --scheduler`.",
)
catalog_job = define_asset_job(
    "catalog_job", selection=AssetSelection.groups("catalog"), description="Rebuild $UMI_DATA/catalog.duckdb."
)
dataset_job = define_asset_job(
    "dataset_job", selection=AssetSelection.groups("dataset"),
    description="Build the training dataset (zarr + LeRobot) from the catalog's selected episodes.",
)
training_job = define_asset_job(
    "training_job", selection=AssetSelection.groups("training"), tags={HEAVY_TAG: "training"},
    description="Train (or resume) the Diffusion Policy on the training dataset (never automatic).",
)
evaluation_job = define_asset_job(
    "evaluation_job", selection=AssetSelection.groups("evaluation"),
    description="Deploy the latest checkpoint closed-loop on the simulated arms and record the success table.",
)
