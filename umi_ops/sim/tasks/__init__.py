"""Registry of virtual tasks (one module each)."""

from umi_ops.sim.tasks.base import Attachment, DemoPlan, Task
from umi_ops.sim.tasks.box_lift import BoxLift
from umi_ops.sim.tasks.cup_arrangement import CupArrangement
from umi_ops.sim.tasks.dynamic_toss import DynamicToss

TASKS: dict[str, Task] = {t.name: t for t in (CupArrangement(), BoxLift(), DynamicToss())}


def get_task(name: str) -> Task:
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(sorted(TASKS))}") from None


__all__ = ["TASKS", "Attachment", "DemoPlan", "Task", "get_task"]
