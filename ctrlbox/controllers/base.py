"""The controller protocol shared by classical and learned controllers, and its options.

A controller is reset before an episode and then called once per control step with a batch of
state estimates ``x`` of shape (B, 4) (B parallel episodes; B = 1 on hardware) and the reward of
the previous step (used by return-conditioned policies). It returns the voltages, shape (B,).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

import ctrlbox.values as values
from ctrlbox.model import FurutaModel


class ControllerError(values.BadValueError):
    """A controller was asked for with a wrong name, option or input."""


@dataclass(frozen=True)
class ControlContext:
    """What a controller is built for: the plant model and the control period (s).

    ``model`` is None on the gym tasks (pendulum, inverted-pendulum), which have no CasADi
    model: the controllers registered for them (learned ones, ``invpend-lqr``) do not read it.
    """

    model: FurutaModel | None
    dt: float = 1.0 / 250.0
    task: str | None = None


@runtime_checkable
class Controller(Protocol):
    """Protocol of every controller (registry entry points must build one)."""

    name: str

    def reset(self, batch_size: int = 1) -> None:
        """Start new episodes (``batch_size`` of them in parallel)."""

    def __call__(self, x: np.ndarray, reward: np.ndarray | None = None) -> np.ndarray:
        """Voltages (B,) for state estimates ``x`` (B, 4) and last rewards (B,) or None."""


class ControllerBase:
    """Convenience base: options as a dataclass, parsed from strings for the CLI.

    Subclasses set ``Options`` (a dataclass whose defaults are the published values, each field's
    range on the field: :func:`ctrlbox.values.field`) and implement
    :meth:`__call__`; they may override :meth:`reset`.
    """

    name: ClassVar[str] = "base"
    Options: ClassVar[type] = object

    def __init__(self, ctx: ControlContext, **options: Any) -> None:
        self.ctx = ctx
        self.options = values.parse(self.Options, options, self.name, error=ControllerError)

    def reset(self, batch_size: int = 1) -> None:
        pass

    def __call__(self, x: np.ndarray, reward: np.ndarray | None = None) -> np.ndarray:
        raise NotImplementedError


def as_batch(x: np.ndarray) -> np.ndarray:
    """View a state or batch of states as (B, 4), refusing other shapes."""
    return values.as_rows(x, 4, "state", ControllerError)


def upright_error(x: np.ndarray) -> np.ndarray:
    """State error from the upright equilibrium, with ``alpha − π`` wrapped to (−π, π]."""
    e = x.copy()
    e[:, 1] = np.mod(x[:, 1], 2 * np.pi) - np.pi
    return e
