"""One dynamic partition per scene folder under ``$UMI_DATA/sessions/``."""

from dagster import DynamicPartitionsDefinition

scenes_partitions = DynamicPartitionsDefinition(name="scenes")
