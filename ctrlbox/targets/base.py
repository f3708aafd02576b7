"""The target protocol: what a controller drives (the simulated plant or a serial rig)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

import ctrlbox.values as values
from ctrlbox.estimators import ESTIMATORS


class TargetError(RuntimeError):
    """The target failed (lost link, stale data, safety stop); the run ends with a zero command."""


class Step(NamedTuple):
    """What one :meth:`Target.step` did: the voltages ``applied`` (B,) (after safety), the
    ``state`` (B, 4) it led to (what reward, termination and recording use: the true state in
    sim, the measured one on a rig), and the ``estimate`` (B, 4) the next command acts on, or
    None where the target makes it on demand (:meth:`Target.read`: a sensor model draws its noise
    only for an estimate that is used)."""

    applied: np.ndarray
    state: np.ndarray
    estimate: np.ndarray | None


@runtime_checkable
class Target(Protocol):
    """A plant the loop drives at a fixed control period ``dt``.

    One control step is one :meth:`step`. ``paced`` is True when :meth:`step` waits for the
    device's next sample (hardware): the loop then keeps time by the target instead of its own
    clock.
    """

    name: str
    dt: float
    paced: bool

    def reset(self, x0: np.ndarray) -> np.ndarray:
        """Start episodes from states ``x0`` (B, 4) where possible; return the actual states."""

    def read(self) -> np.ndarray:
        """The state estimates (B, 4) the controller acts on: of the state :meth:`reset` or the
        last :meth:`step` left."""

    def step(self, u: np.ndarray) -> Step:
        """Send commands (B,) to the motors through the target's safety, one control period on."""

    def stop(self) -> None:
        """Command zero volts now. Called on every exit path; must not raise."""

    def close(self) -> None:
        """Release resources (after :meth:`stop`)."""


@dataclass(frozen=True)
class SensorModel(values.Checked):
    """Encoder model of the simulated target (and a description of the real one).

    counts_per_rev : encoder resolution; angles are quantized to 2π/counts_per_rev.
    noise_counts : standard deviation of Gaussian noise added before quantization, in counts.
    latency_steps : the controller sees the measurement taken this many control periods ago.
    estimator : state estimator that turns the angles into the full state (``kalman``, ``diff``).
    """

    counts_per_rev: int = values.field(2048, 4, 2**24)
    noise_counts: float = values.field(0.0, 0.0, 1e6)
    latency_steps: int = values.field(1, 0, 1000)  # a delay line of that many states
    estimator: str = values.field("kalman", choices=tuple(ESTIMATORS))


@dataclass(frozen=True)
class TargetConfig:
    """Everything a target may be configured with; each target reads the fields it needs.

    sensor_model : simulated encoders and estimator (``sim``); None means the controller sees the
        true state.
    seed : seed of the target's own randomness (sensor noise).
    voltage_limit : clamp of the motor command, V.
    options : target-specific extras (name → value) from plugins.
    task : the task's name (the ``gymnasium`` target runs that task's environments).
    """

    sensor_model: SensorModel | None = None
    seed: int | None = None
    voltage_limit: float = 5.0
    options: dict = field(default_factory=dict)
    task: str | None = None
