"""The tasks and their registry: the Furuta tasks (``swingup``, ``stabilize``:
:mod:`ctrlbox.tasks.furuta`, their gymnasium environments in :mod:`ctrlbox.tasks.envs`) and the
gymnasium ones (``pendulum``, ``inverted-pendulum``: :mod:`ctrlbox.tasks.gym_tasks`); what every
task brings is :class:`~ctrlbox.tasks.task.Task`."""

from __future__ import annotations

from ctrlbox.tasks.furuta import FURUTA_TASKS, HORIZON, observation, out_of_bounds, reward
from ctrlbox.tasks.gym_tasks import GYM_TASKS
from ctrlbox.tasks.task import KINDS, Task

TASKS: dict[str, Task] = {**FURUTA_TASKS, **GYM_TASKS}


def get_task(name: str | Task) -> Task:
    """The task called ``name`` (a :class:`Task` is returned as it is); an unknown name lists the
    valid ones."""
    if isinstance(name, Task):
        return name
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)}")
    return TASKS[name]


def check_controller(name: str, task: Task) -> None:
    """Raise ValueError unless the registered controller ``name`` (or ``A+B`` handover) runs on
    ``task``. A controller class says where it runs with ``tasks``, a tuple of task names (None:
    any task, e.g. a learned policy, which its checkpoint ties to one); a class without it is a
    Furuta controller (the protocol's original (B, 4) state estimates and volts)."""
    from ctrlbox.registry import controller_class

    parts = name.split("+")
    if task.is_gym and len(parts) > 1:
        raise ValueError(f"a handover pair ({name}) runs on the Furuta tasks, not on {task.name!r}")
    for part in parts:
        tasks = getattr(controller_class(part), "tasks", tuple(FURUTA_TASKS))
        if tasks is not None and task.name not in tasks:
            raise ValueError(
                f"controller {part!r} runs on {', '.join(tasks)}, not on {task.name!r}; "
                f"{task.name}'s experts: {', '.join(task.experts)}"
            )


__all__ = [
    "HORIZON",
    "KINDS",
    "TASKS",
    "Task",
    "check_controller",
    "get_task",
    "observation",
    "out_of_bounds",
    "reward",
]
