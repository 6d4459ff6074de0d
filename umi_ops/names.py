"""The names other code and people rely on: Dagster asset keys, the Parquet tables each asset
writes, and the DuckDB catalog's views with the asset and table each is built from.

One module, shared by the catalog (:mod:`umi_ops.catalog`), the Dagster side (``pipelines/``) and
the design document's test (``tests/test_design_doc.py``, which checks these names against
``pipelines.definitions`` and ``docs/DESIGN.md`` section 5). Plain strings only: no Dagster, no
heavy import, so anything may import it.

Artifacts of a per-scene asset lie under ``$UMI_DATA/artifacts/<asset>/``: an asset of one table
(named as the asset) writes ``<scene>.parquet``, an asset of several ``<scene>/<table>.parquet``
(:func:`umi_ops.artifacts.write_artifact`).
"""

from __future__ import annotations

from dataclasses import dataclass

# --- assets (Dagster asset keys), in flow order --------------------------------------------------
RAW_VIDEOS = "raw_videos"
VIDEO_TIMESTAMPS = "video_timestamps"
TAG_DETECTIONS = "tag_detections"
GRIPPER_CALIBRATION = "gripper_calibration"
CAMERA_CALIBRATION = "camera_calibration"
SCENE_MAP = "scene_map"
LOCALIZED_TRAJECTORIES = "localized_trajectories"
FILTERED_EPISODES = "filtered_episodes"
EPISODE_CATALOG = "episode_catalog"
TRAINING_DATASET = "training_dataset"
TRAINED_CHECKPOINT = "trained_checkpoint"
POLICY_EVALUATION = "policy_evaluation"

#: The per-scene assets (partitioned by scene, materialized together by ``scene_job``), in flow order.
SCENE_ASSETS: tuple[str, ...] = (RAW_VIDEOS, VIDEO_TIMESTAMPS, TAG_DETECTIONS, GRIPPER_CALIBRATION,
                                 CAMERA_CALIBRATION, SCENE_MAP, LOCALIZED_TRAJECTORIES, FILTERED_EPISODES)
#: Every asset of ``pipelines.definitions``, in flow order.
ASSETS: tuple[str, ...] = (*SCENE_ASSETS, EPISODE_CATALOG, TRAINING_DATASET, TRAINED_CHECKPOINT, POLICY_EVALUATION)

#: The Parquet tables each per-scene asset writes through the IO manager. A one-table asset's table
#: carries the asset's name.
TABLES: dict[str, tuple[str, ...]] = {
    RAW_VIDEOS: (RAW_VIDEOS,),
    VIDEO_TIMESTAMPS: ("videos", "frames", "imu"),
    TAG_DETECTIONS: (TAG_DETECTIONS,),
    GRIPPER_CALIBRATION: ("gripper_calibrations", "widths"),
    CAMERA_CALIBRATION: (CAMERA_CALIBRATION,),
    SCENE_MAP: ("map_summary", "keyframes"),
    LOCALIZED_TRAJECTORIES: ("trajectories", "localization"),
    FILTERED_EPISODES: ("episodes", "steps", "feasibility"),
}


def table_glob(asset: str, table: str) -> str:
    """Where ``asset``'s ``table`` lies for every scene, relative to the data root (a glob)."""
    tables = TABLES.get(asset, ())
    if table not in tables:
        raise KeyError(f"asset {asset!r} writes no table {table!r}; its tables: {', '.join(tables) or 'none'}")
    return f"artifacts/{asset}/*.parquet" if tables == (asset,) else f"artifacts/{asset}/*/{table}.parquet"


@dataclass(frozen=True)
class View:
    """A catalog view: ``SELECT *`` over one table of one asset, every scene's file unioned by name.

    ``required``: the catalog refuses to build without the view's files once any scene has entered the
    pipeline (see :func:`umi_ops.catalog.build_catalog`); an optional view is left out while it has none."""

    name: str
    asset: str
    table: str
    required: bool = True

    @property
    def pattern(self) -> str:
        """The view's files, relative to the data root (a glob)."""
        return table_glob(self.asset, self.table)


#: The views of ``$UMI_DATA/catalog.duckdb``, in flow order. Every one reads a ``scene_job`` asset, whose
#: run always writes all its tables (empty ones included), so all are required.
VIEWS: tuple[View, ...] = (
    View("raw_videos", RAW_VIDEOS, RAW_VIDEOS),
    View("videos", VIDEO_TIMESTAMPS, "videos"),
    View("frames", VIDEO_TIMESTAMPS, "frames"),
    View("imu", VIDEO_TIMESTAMPS, "imu"),
    View("tag_detections", TAG_DETECTIONS, TAG_DETECTIONS),
    View("gripper_calibrations", GRIPPER_CALIBRATION, "gripper_calibrations"),
    View("gripper_widths", GRIPPER_CALIBRATION, "widths"),
    View("camera_calibrations", CAMERA_CALIBRATION, CAMERA_CALIBRATION),
    View("scene_maps", SCENE_MAP, "map_summary"),
    View("map_keyframes", SCENE_MAP, "keyframes"),
    View("trajectories", LOCALIZED_TRAJECTORIES, "trajectories"),
    View("localization", LOCALIZED_TRAJECTORIES, "localization"),
    View("episodes", FILTERED_EPISODES, "episodes"),
    View("steps", FILTERED_EPISODES, "steps"),
    View("feasibility", FILTERED_EPISODES, "feasibility"),
)

#: The asset whose files show that a scene has entered the pipeline (the first of ``scene_job``).
FIRST_SCENE_ASSET = RAW_VIDEOS


def catalog_assets() -> tuple[str, ...]:
    """The assets the catalog's views read, in flow order (``episode_catalog``'s upstream assets)."""
    used = {v.asset for v in VIEWS}
    return tuple(a for a in ASSETS if a in used)
