"""A uniformly random policy: each step's command drawn from U(−bound, +bound), independent of the
state, where the bound is the task's action bound (Furuta: the motor's voltage limit; Pendulum-v1:
2 N·m; InvertedPendulum-v5: 3).

What it is for: the floor of a task's returns. Trajectory quality (TQ, Schweighofer et al. 2021,
the paper's dataset table) places a dataset's mean return between a random policy's return and
the best a task allows, ``(mean − random) / (best − random)``; D4RL's "random" datasets are the
same policy's rollouts. ``ctrlbox eval -c random --task pendulum --episodes 100`` measures it, and
``ctrlbox grid datasets`` writes it for each task of an experiment.

Every episode of a run draws from its own stream, ``numpy.random.SeedSequence([seed, i])`` for
the run's i-th episode, so an episode's commands depend neither on the batch size nor on the
other episodes; a second run with the same seed repeats them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

import ctrlbox.values as values
from ctrlbox.controllers.base import ControlContext, ControllerBase, ControllerError


@dataclass(frozen=True)
class RandomOptions(values.Checked):
    """Options of :class:`RandomController`.

    seed : seed of the commands (episode i of a run draws from ``SeedSequence([seed, i])``).
    scale : the draw's bound as a share of the task's action bound (1: all of it).
    """

    seed: int = values.field(0, 0, 2**32 - 1)
    scale: float = values.field(1.0, 0.0, 1.0, low_open=True)


class RandomController(ControllerBase):
    """Uniformly random commands in the task's action bound, whatever the state."""

    name: ClassVar[str] = "random"
    Options: ClassVar[type] = RandomOptions
    tasks: ClassVar[tuple[str, ...] | None] = None  # any task: it reads nothing of the state

    def __init__(self, ctx: ControlContext, **options: object) -> None:
        super().__init__(ctx, **options)
        from ctrlbox.tasks import get_task

        if ctx.task is not None:
            task = get_task(ctx.task)
            self.bound, self.state_dim = float(task.max_action), task.state_dim
        elif ctx.model is not None:  # a Furuta run without a task named: the motor's limit
            self.bound, self.state_dim = float(ctx.model.params.voltage_limit), 4
        else:
            raise ControllerError("random: needs the task (or the plant) it draws commands for")
        self.bound *= self.options.scale
        self._episodes = 0  # episodes begun so far in this run: the next one's stream index
        self._streams: list[np.random.Generator] = []

    def reset(self, batch_size: int = 1) -> None:
        first, self._episodes = self._episodes, self._episodes + batch_size
        seed = self.options.seed
        self._streams = [
            np.random.default_rng(np.random.SeedSequence([seed, i]))
            for i in range(first, first + batch_size)
        ]

    def __call__(self, x: np.ndarray, reward: np.ndarray | None = None) -> np.ndarray:
        x = values.as_rows(x, self.state_dim, f"{self.name}'s input", ControllerError)
        if len(self._streams) != len(x):
            raise ControllerError(
                f"random: a batch of {len(x)} states after a reset for {len(self._streams)}; "
                "call reset(batch_size) before each batch of episodes"
            )
        return np.array([s.uniform(-self.bound, self.bound) for s in self._streams])
