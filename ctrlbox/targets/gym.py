"""The gymnasium target: a gym task's environments (``pendulum``, ``inverted-pendulum``), batched
through gymnasium's vector API, driven by the one control loop (:mod:`ctrlbox.loop`).

``reset`` takes the episodes' reset seeds (:meth:`ctrlbox.tasks.task.Task.starts` gives them:
one column, episode ``i``'s seed drawn from ``SeedSequence([seed, i])``, so an episode's start
depends on neither the batch size nor the other episodes) and runs
``gymnasium.make_vec(env_id, B, vectorization_mode="sync")``; what a controller reads is the
environment's observation (B, state_dim), as float64. ``step`` clips the actions to the action
space (what the environment accepts, and what stable-baselines3 does before a step) and steps
the environments once. A gym task's environment rewards and ends its own episodes: this target's
:meth:`reward` and :meth:`terminated` give the last step's, and the loop reads them where a
Furuta task has its own functions. The vector environments autoreset on the step after an
episode ends (gymnasium's default); the loop sends a finished episode zero actions and records
nothing of it until the batch is done.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ctrlbox.targets.base import Step, TargetConfig
from ctrlbox.tasks import get_task
from ctrlbox.tasks.gym_tasks import make_vec_env


class GymTarget:
    """B environments of a gym task (see the module docstring)."""

    name = "gymnasium"
    paced = False

    def __init__(self, model: Any, dt: float, config: TargetConfig | None = None) -> None:
        config = config or TargetConfig()
        task = get_task(config.task) if config.task else None
        if task is None or not task.is_gym:
            raise ValueError(
                "the gymnasium target runs the gym tasks (pendulum, inverted-pendulum); "
                f"task {config.task!r} runs on the sim or hw target"
            )
        if config.options:
            raise ValueError(
                f"the gymnasium target takes no target options, got {sorted(config.options)}"
            )
        if task.act_dim != 1:
            raise ValueError(f"task {task.name!r}: the loop drives one action, not {task.act_dim}")
        self.task = task
        self.dt = task.dt
        self._envs: dict[int, Any] = {}  # one vector environment per batch size
        self._env: Any = None
        self._obs = np.zeros((1, task.state_dim))
        self._reward = np.zeros(1)
        self._ended = np.zeros(1, dtype=bool)

    def reset(self, x0: np.ndarray) -> np.ndarray:
        seeds = [int(s) for s in np.asarray(x0).reshape(-1)]
        n = len(seeds)
        if n not in self._envs:
            self._envs[n] = make_vec_env(self.task, n)
        self._env = self._envs[n]
        space = self._env.single_action_space
        self._low, self._high, self._dtype = space.low[0], space.high[0], space.dtype
        obs, _ = self._env.reset(seed=seeds)
        self._obs = np.asarray(obs, dtype=float)
        self._reward = np.zeros(n)
        self._ended = np.zeros(n, dtype=bool)
        return self._obs.copy()

    def read(self) -> np.ndarray:
        return self._obs

    def step(self, u: np.ndarray) -> Step:
        n = self._obs.shape[0]
        applied = np.clip(np.asarray(u, dtype=float).reshape(n), self._low, self._high)
        obs, reward, terminated, _, _ = self._env.step(applied.reshape(n, 1).astype(self._dtype))
        self._obs = np.asarray(obs, dtype=float)
        self._reward = np.asarray(reward, dtype=float)
        # Truncation is the environment's time limit, the task's horizon: the loop ends there.
        self._ended = np.asarray(terminated, dtype=bool)
        return Step(applied, self._obs, self._obs)

    def reward(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        """The environments' rewards of the last step (the task's reward on a gym task)."""
        return self._reward

    def terminated(self, x: np.ndarray) -> np.ndarray:
        """Which environments ended (terminated) on the last step."""
        return self._ended

    def stop(self) -> None:
        pass  # an environment holds no motor: nothing runs between steps

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()
