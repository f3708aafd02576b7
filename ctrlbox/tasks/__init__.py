"""The tasks and their registry: the Furuta tasks (``swingup``, ``stabilize``:
:mod:`ctrlbox.tasks.furuta`, their gymnasium environments in :mod:`ctrlbox.tasks.envs`), the
gymnasium ones (``pendulum``, ``inverted-pendulum``: :mod:`ctrlbox.tasks.gym_tasks`), and any an
installed package registers under the entry-point group ``ctrlbox.tasks`` (README, "Adding a
task"); what every task brings is :class:`~ctrlbox.tasks.task.Task`."""

from __future__ import annotations

import warnings
from collections.abc import Iterable
from importlib.metadata import EntryPoint, entry_points

from ctrlbox.tasks.furuta import FURUTA_TASKS, HORIZON, observation, out_of_bounds, reward
from ctrlbox.tasks.gym_tasks import GYM_TASKS
from ctrlbox.tasks.task import KINDS, Task

TASK_GROUP = "ctrlbox.tasks"


def plugin_tasks(eps: Iterable[EntryPoint], taken: Iterable[str]) -> dict[str, Task]:
    """The tasks the entry points ``eps`` name (each a :class:`Task`, or a callable returning
    one, named as its entry point). One that fails to load, is no Task, is named otherwise, or
    takes a name in ``taken`` is left out with a one-line warning: a broken plugin never stops
    ctrlbox."""
    found: dict[str, Task] = {}
    taken = set(taken)
    for ep in eps:
        where = f"task plugin {ep.name!r} ({ep.value})"
        try:
            task = ep.load()
            if callable(task) and not isinstance(task, Task):
                task = task()
        except Exception as exc:  # a plugin's own bug: say it and go on without it
            warnings.warn(f"{where} could not be loaded, left out: {exc}", stacklevel=2)
            continue
        if not isinstance(task, Task):
            why = "is not a ctrlbox.tasks.Task"
        elif task.name != ep.name:
            why = f"is named {task.name!r}"
        elif ep.name in taken:
            why = "takes a name already registered"
        else:
            found[ep.name] = task
            taken.add(ep.name)
            continue
        warnings.warn(f"{where} {why}, left out", stacklevel=2)
    return found


TASKS: dict[str, Task] = {**FURUTA_TASKS, **GYM_TASKS}
TASKS.update(plugin_tasks(entry_points(group=TASK_GROUP), TASKS))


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
    "TASK_GROUP",
    "Task",
    "check_controller",
    "get_task",
    "observation",
    "out_of_bounds",
    "plugin_tasks",
    "reward",
]
