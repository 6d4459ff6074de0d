"""One dynamic partition per scene folder under ``$UMI_DATA/sessions/``, and how a scene's steps are ordered."""

from dagster import DynamicPartitionsDefinition

scenes_partitions = DynamicPartitionsDefinition(name="scenes")

#: Op tags of the steps on a scene's critical path (ingest, the camera model, the map, localization, episodes):
#: where a scene's steps run side by side (``umi run --executor multiprocess``, as many at once as there are cores),
#: a ready step with these starts before the asset checks and the tag search, which have the time to wait.
CRITICAL_PATH = {"dagster/priority": "1"}
