"""Classical behaviour policies for the offline datasets, and the batched rollout they share.

A classical expert is any registered controller or ``A+B`` handover pair (e.g. ``energy+lqr``) run
on a Furuta task by the core loop on the batched simulated target, or on a gym task
(``pendulum``, ``inverted-pendulum``) on the environments themselves through gymnasium's vector
API (the ``gymnasium`` target of :mod:`ctrlbox.targets.gym`), both in the one loop; optionally
with Gaussian noise added to its command before the plant (:class:`NoisyController`). PPO
behaviour policies are in :mod:`ctrlbox.learned.ppo`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from ctrlbox.console import progress_bar
from ctrlbox.controllers.base import ControlContext, Controller
from ctrlbox.loop import simulate
from ctrlbox.model import FurutaModel, FurutaParams
from ctrlbox.results import EpisodeResult
from ctrlbox.tasks import Task, get_task

_PASSED_THROUGH = ("mode", "mode_names", "switches")


# ---------------------------------------------------------------------- controller wrappers
class NoisyController:
    """``controller`` with Gaussian noise N(0, ``sigma``²) (V) added to every command.

    The noisy command is what the loop records and charges, and what reaches the arm limit and the
    clamp. A handover's ``mode``, ``mode_names`` and ``switches`` pass through. With
    ``keep_intended`` the commands before the noise (the expert's intended ones) are kept in
    ``intended``: per batch (each reset), one (B,) array a step.
    """

    def __init__(
        self,
        controller: Controller,
        sigma: float,
        rng: np.random.Generator,
        keep_intended: bool = False,
    ) -> None:
        if sigma < 0:
            raise ValueError(f"action noise must be >= 0 V, got {sigma}")
        self.controller = controller
        self.sigma = float(sigma)
        self.rng = rng
        base = getattr(controller, "name", type(controller).__name__)
        self.name = f"{base}~N(0,{self.sigma:g}²)" if self.sigma else base
        self.keep_intended = keep_intended
        self.intended: list[list[np.ndarray]] = []

    def __getattr__(self, name: str) -> Any:
        if name in _PASSED_THROUGH:
            return getattr(self.__dict__["controller"], name)
        raise AttributeError(name)

    def reset(self, batch_size: int = 1) -> None:
        self.controller.reset(batch_size)
        if self.keep_intended:
            self.intended.append([])

    def __call__(self, x: np.ndarray, reward: np.ndarray | None = None) -> np.ndarray:
        u = np.asarray(self.controller(x, reward), dtype=float).reshape(-1)
        if self.keep_intended:
            self.intended[-1].append(u.copy())
        if self.sigma:
            u = u + self.rng.normal(0.0, self.sigma, size=u.shape)
        return u


# ---------------------------------------------------------------------- batched rollouts
def control_context(task: Task | str, params: FurutaParams | None = None) -> ControlContext:
    """What a controller of ``task`` is built with: the Furuta plant model (of ``params``,
    default the paper's rig) and the control period, or for a gym task no model (its controllers
    read their environment) and its dt."""
    spec = get_task(task)
    model = None if spec.is_gym else FurutaModel(params, backend="auto")
    return ControlContext(model=model, dt=spec.dt, task=spec.name)


def rollout(
    controller: Controller,
    task: str,
    episodes: int,
    seed: int = 0,
    batch_size: int = 50,
    show_progress: bool = True,
    label: str = "episodes",
    model: FurutaModel | None = None,
) -> list[EpisodeResult]:
    """``episodes`` episodes of ``controller`` on ``task``, ``batch_size`` at a time: on the
    simulated plant (Furuta tasks) or the task's gymnasium environments (gym tasks).

    A gym task's episodes hold as their actions what the environments got: the controller's
    actions clipped to the action space (a dataset's actions are valid actions of its
    environment); a Furuta task's hold the controller's commands (``applied`` has what the motor
    got after the soft arm limit). ``model``: the Furuta plant (default the paper's)."""
    spec = get_task(task)
    batch = min(batch_size, episodes)
    with progress_bar(label, episodes, show_progress) as set_done:
        result = simulate(
            controller,
            spec,
            episodes,
            seed,
            batch,
            on_episode=lambda i, _: set_done(i + 1),
            model=model,
        )
    if result.stop_reason:
        raise RuntimeError(f"collection stopped: {result.stop_reason}")
    if spec.is_gym:
        return [dataclasses.replace(ep, actions=ep.applied.copy()) for ep in result.episodes]
    return result.episodes


ACTION_LABELS = ("applied", "intended")


def collect_classical(
    task: str,
    behavior: str,
    episodes: int,
    seed: int = 0,
    action_noise: float = 0.0,
    batch_size: int = 50,
    show_progress: bool = True,
    action_labels: str = "applied",
    params: FurutaParams | None = None,
) -> list[EpisodeResult]:
    """Episodes of the registered controller (or ``A+B`` handover) ``behavior`` on ``task``, on
    the plant of ``params`` (default the paper's rig; the controller is designed on it too).

    ``action_noise`` is the standard deviation (V) of Gaussian noise added to each command; its
    generator is seeded from ``seed`` apart from the start states. ``action_labels`` says which
    command the episodes record as their actions: ``applied`` (the noisy one the plant got) or
    ``intended`` (the expert's, before the noise: the states the noise leads to, labelled with what
    the expert would do there, as DART does). Rewards are those of the applied commands either way.
    """
    if action_labels not in ACTION_LABELS:
        raise ValueError(
            f"unknown action labels {action_labels!r}; valid: {', '.join(ACTION_LABELS)}"
        )
    from ctrlbox.registry import make_controller
    from ctrlbox.tasks import check_controller

    spec = get_task(task)
    check_controller(behavior, spec)
    ctx = control_context(spec, params)
    controller = make_controller(behavior, ctx)
    rng = np.random.default_rng([seed, 1])
    noisy = NoisyController(controller, action_noise, rng, keep_intended=action_labels != "applied")
    result = rollout(noisy, task, episodes, seed, batch_size, show_progress, model=ctx.model)
    if action_labels == "applied":
        return result
    # The loop runs the episodes batch after batch, in order: one (B, T) block of commands each.
    rows = (row for batch in noisy.intended for row in np.stack(batch, axis=1))
    if spec.is_gym:  # the environments got (and the episodes hold) actions in the action space
        rows = (np.clip(row, -spec.max_action, spec.max_action) for row in rows)
    return [
        dataclasses.replace(ep, actions=row[: ep.steps].copy())
        for ep, row in zip(result, rows, strict=True)
    ]
