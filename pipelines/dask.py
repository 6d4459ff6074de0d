"""The scene job's steps as tasks on a Dask cluster: Dagster's Dask executor (dagster-dask), adapted.

Each step is one task, submitted with the futures of the steps it reads from, so Dask runs a scene's
independent stages side by side and never a stage before its inputs. A worker runs its step with
``dagster_dask``'s own worker function (the step through Dagster's execution plan, on the instance the run
belongs to, its outputs through the run's IO manager on the shared data root), and the events go back to the
run. Two things differ from ``dagster_dask.dask_executor``, both bugs there with the Dask of this project:
its task arguments are handed to Dask's task-spec parser, which walks into tuples and fails on Dagster's
records ("Iteration is not allowed on `@record` KeyRangesPartitionsSubset"), so here they travel wrapped in
one opaque object; and its task keys are ``job.step``, the same for every run, so two scenes submitted to one
scheduler at once would share results, so here the run id is part of each key.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

from dagster import Executor, Field, StringSource, multiple_process_executor_requirements
from dagster._core.definitions.executor_definition import executor
from dagster._core.events import DagsterEvent
from dagster._core.execution.context.system import PlanOrchestrationContext
from dagster._core.execution.plan.plan import ExecutionPlan
from dagster._core.execution.retries import RetryMode


class _Opaque:
    """Arguments Dask passes to the worker as they are (its parser does not look inside)."""

    def __init__(self, *args: Any) -> None:
        self.args = args


def _execute_step(dependencies: list[Any], packed: _Opaque) -> Sequence[DagsterEvent]:
    """On a worker: the step, once the steps it depends on (``dependencies``, their results) are done."""
    from dagster_dask.executor import query_on_dask_worker

    return query_on_dask_worker(dependencies, *packed.args)


class DaskExecutor(Executor):
    def __init__(self, scheduler: str | None) -> None:
        self.scheduler = scheduler

    @property
    def retries(self) -> RetryMode:
        return RetryMode.DISABLED

    def execute(self, plan_context: PlanOrchestrationContext, execution_plan: ExecutionPlan) -> Iterator[DagsterEvent]:
        import dask.distributed

        instance = plan_context.instance
        if not instance.is_persistent:
            raise ValueError("steps on a Dask cluster need a persistent Dagster instance ($DAGSTER_HOME)")
        run = plan_context.dagster_run
        futures: dict[str, Any] = {}
        with dask.distributed.Client(self.scheduler) as client:
            for level in execution_plan.get_steps_to_execute_by_level():
                for step in level:
                    deps = [futures[k] for inp in step.step_inputs for k in inp.dependency_keys]
                    packed = _Opaque(plan_context.reconstructable_job, run, plan_context.run_config, [step.key],
                                     instance.get_ref(), execution_plan.known_state)
                    futures[step.key] = client.submit(_execute_step, deps, packed, pure=False,
                                                      key=f"{plan_context.job_name}.{step.key}.{run.run_id}")
            for _, events in dask.distributed.as_completed(list(futures.values()), with_results=True):
                yield from events


@executor(
    name="dask",
    requirements=multiple_process_executor_requirements(),
    config_schema={"scheduler": Field(StringSource, is_required=False,
                                      description="The Dask scheduler's address, e.g. tcp://host:8786 (default: a "
                                                  "local cluster of this machine's cores).")},
)
def dask_executor(init_context: Any) -> DaskExecutor:
    """Every step of the run a task on a Dask cluster (module docstring)."""
    return DaskExecutor(init_context.executor_config.get("scheduler"))
