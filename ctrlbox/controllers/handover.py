"""Handover supervisor: a swing-up controller hands over to a stabilizer near upright."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import ctrlbox.values as values
from ctrlbox.controllers.base import Controller, ControllerError, as_batch

SWINGUP, STABILIZE = 0, 1


@dataclass(frozen=True)
class HandoverOptions(values.Checked):
    """Options of :class:`HandoverSupervisor`.

    handover_angle : capture region, degrees from upright: the stabilizer takes over inside it.
    hysteresis : extra degrees beyond ``handover_angle`` before control returns to the swing-up.
    max_rate : the pendulum rate (rad/s) must also be below this to hand over (a fast pass through
        upright is not caught); ``inf`` disables the check.
    """

    handover_angle: float = values.field(20.0, 0.0, 180.0, low_open=True, high_open=True)
    hysteresis: float = values.field(10.0, 0.0, 180.0, high_open=True)
    max_rate: float = values.field(float("inf"), 0.0, float("inf"), low_open=True)

    def __post_init__(self) -> None:
        values.validate(self)
        if self.handover_angle + self.hysteresis >= 180:
            raise ControllerError(
                "handover angle + hysteresis must be < 180 degrees, got "
                f"{self.handover_angle:g} + {self.hysteresis:g}"
            )


class HandoverSupervisor:
    """Runs ``swingup`` and hands over to ``stabilizer`` inside a capture region around upright.

    Law
    ---
    mode ← stabilizer when |α − π| < handover_angle (and |α̇| < max_rate);
    mode ← swing-up when |α − π| > handover_angle + hysteresis. Both controllers are called every
    step (so that policies with memory see the whole history); the active one's command is used.
    Every switch is recorded in :attr:`switches` as (step, from_mode, to_mode) per episode.
    """

    def __init__(
        self,
        swingup: Controller,
        stabilizer: Controller,
        options: HandoverOptions | None = None,
    ) -> None:
        self.swingup = swingup
        self.stabilizer = stabilizer
        self.options = options or HandoverOptions()
        self._capture = np.radians(self.options.handover_angle)
        self._release = np.radians(self.options.handover_angle + self.options.hysteresis)
        self.name = f"{swingup.name}+{stabilizer.name}"
        self.mode_names = (swingup.name, stabilizer.name)
        self.reset(1)

    def reset(self, batch_size: int = 1) -> None:
        self.swingup.reset(batch_size)
        self.stabilizer.reset(batch_size)
        self.mode = np.full(batch_size, SWINGUP, dtype=np.int64)
        self.switches: list[list[tuple[int, str, str]]] = [[] for _ in range(batch_size)]
        self.step_index = 0

    def __call__(self, x: np.ndarray, reward: np.ndarray | None = None) -> np.ndarray:
        x = as_batch(x)
        if x.shape[0] != self.mode.shape[0]:
            raise ControllerError(
                f"handover was reset for {self.mode.shape[0]} episodes but got {x.shape[0]} states"
            )
        err = np.abs(np.mod(x[:, 1], 2 * np.pi) - np.pi)  # rad from upright
        capture = (err < self._capture) & (np.abs(x[:, 3]) < self.options.max_rate)
        release = err > self._release
        new_mode = np.where(capture, STABILIZE, np.where(release, SWINGUP, self.mode))
        if (new_mode != self.mode).any():
            for i in np.flatnonzero(new_mode != self.mode):
                self.switches[i].append(
                    (self.step_index, self.mode_names[self.mode[i]], self.mode_names[new_mode[i]])
                )
        self.mode = new_mode
        u_swing = np.asarray(self.swingup(x, reward), dtype=float).reshape(-1)
        u_stab = np.asarray(self.stabilizer(x, reward), dtype=float).reshape(-1)
        self.step_index += 1
        return np.where(self.mode == STABILIZE, u_stab, u_swing)


class TimedHandover:
    """Runs ``first`` for ``after_steps`` control steps, then ``second`` (the paper's rig
    experiment: a classical expert swings up and holds, then the policy under test takes over).

    Both are called every step, so a policy with memory has seen the whole history when it
    takes over. The switch is recorded in :attr:`switches` like the handover supervisor's.
    """

    def __init__(self, first: Controller, second: Controller, after_steps: int) -> None:
        if after_steps < 0:
            raise ControllerError(f"the takeover step must be >= 0, got {after_steps}")
        self.first, self.second, self.after_steps = first, second, int(after_steps)
        self.name = f"{first.name}→{second.name}@{after_steps}"
        self.mode_names = (first.name, second.name)
        self.reset(1)

    def reset(self, batch_size: int = 1) -> None:
        self.first.reset(batch_size)
        self.second.reset(batch_size)
        self.mode = np.zeros(batch_size, dtype=np.int64)
        self.switches: list[list[tuple[int, str, str]]] = [[] for _ in range(batch_size)]
        self.step_index = 0

    def __call__(self, x: np.ndarray, reward: np.ndarray | None = None) -> np.ndarray:
        x = as_batch(x)
        if self.step_index == self.after_steps:
            self.mode[:] = 1
            for sw in self.switches:
                sw.append((self.step_index, *self.mode_names))
        u_first = np.asarray(self.first(x, reward), dtype=float).reshape(-1)
        u_second = np.asarray(self.second(x, reward), dtype=float).reshape(-1)
        self.step_index += 1
        return u_second if self.mode[0] == 1 else u_first
