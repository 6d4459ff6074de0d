"""What the multiprocess executor's fork server loads once, so that each step's process starts with it.

``umi run --executor multiprocess`` (and ``auto`` on real GoPro footage) runs every step in a process forked from
a server that imports :data:`pipelines.run.PRELOAD`. This module is the last of them: it resolves ``scene_job``
from ``pipelines.definitions`` the way a step's process does (Dagster caches the result), which each step's
process would otherwise do again on its own (0.5 s a step on this machine, its asset graph and job built anew).
"""

from dagster._core.definitions.reconstruct import ReconstructableRepository

from pipelines.run import REPOSITORY

ReconstructableRepository.for_module(*REPOSITORY).get_reconstructable_job("scene_job").get_definition()
