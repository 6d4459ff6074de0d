"""Dagster definitions: scenes as dynamic partitions, one thin asset per stage.

Loaded by ``workspace.yaml`` (``dagster dev``), by ``umi run`` and by the tests.
"""

from dagster import Definitions

from pipelines.assets.catalog import episode_catalog
from pipelines.assets.dataset import training_dataset
from pipelines.assets.episodes import filtered_episodes
from pipelines.assets.evaluation import policy_evaluation
from pipelines.assets.ingest import raw_videos, video_timestamps
from pipelines.assets.markers import gripper_calibration, tag_detections
from pipelines.assets.slam import camera_calibration, localized_trajectories, scene_map
from pipelines.assets.training import trained_checkpoint
from pipelines.io import ParquetIOManager
from pipelines.jobs import catalog_job, dataset_job, evaluation_job, scene_job, scene_job_dask, training_job
from pipelines.resources import UmiData
from pipelines.sensors import catalog_after_scene_run, dataset_automation, scene_folder_sensor

defs = Definitions(
    assets=[raw_videos, video_timestamps, tag_detections, gripper_calibration, camera_calibration, scene_map,
            localized_trajectories, filtered_episodes, episode_catalog, training_dataset, trained_checkpoint,
            policy_evaluation],
    jobs=[scene_job, scene_job_dask, catalog_job, dataset_job, training_job, evaluation_job],
    sensors=[scene_folder_sensor, catalog_after_scene_run, dataset_automation],
    resources={"umi": UmiData(), "parquet_io": ParquetIOManager()},
)
