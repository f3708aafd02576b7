"""Targets a controller drives: the simulated plant and the gym tasks' environments here, the
serial rig in ``ctrlbox.hw``."""

from __future__ import annotations

from typing import Any

from ctrlbox.targets.base import SensorModel, Step, Target, TargetConfig, TargetError


def simulated_target(task: Any, model: Any = None, config: TargetConfig | None = None) -> Target:
    """The simulated target of ``task`` (a :class:`~ctrlbox.tasks.task.Task`): its gymnasium
    environments for a gym task, else the Furuta plant ``model`` (default: the paper's, compiled
    where a compiler is found) on the ``sim`` target."""
    import dataclasses

    config = dataclasses.replace(config or TargetConfig(), task=task.name)
    if task.is_gym:
        from ctrlbox.targets.gym import GymTarget

        return GymTarget(None, task.dt, config)
    from ctrlbox.model import FurutaModel
    from ctrlbox.targets.sim import SimTarget

    return SimTarget(model or FurutaModel(backend="auto"), task.dt, config)


__all__ = ["SensorModel", "Step", "Target", "TargetConfig", "TargetError", "simulated_target"]
