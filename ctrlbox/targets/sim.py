"""The simulated target: the CasADi plant, optionally seen through a sensor model."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

import ctrlbox.values as values
from ctrlbox.model import FurutaModel
from ctrlbox.targets.base import SensorModel, Step, TargetConfig
from ctrlbox.targets.safety import soft_arm_limit


@dataclass(frozen=True)
class SimOptions(values.Checked):
    """Options of the ``sim`` target: ``ctrlbox run --sensor-model --sensor-noise 0.5`` (each
    field a flag of ``run``; ``--target-option KEY=VALUE`` too).

    sensor_model : simulate the encoders (the plant's counts per revolution) and estimate the
        state from them; without it the controller sees the true state.
    sensor_noise : encoder noise, counts (standard deviation, before quantization).
    sensor_latency : measurement delay, control periods.
    estimator : state estimator of the sensor model: kalman or diff.
    """

    sensor_model: bool = False
    # The sensor model's fields, with their defaults and ranges (SensorModel's).
    sensor_noise: float = values.field_like(SensorModel, "noise_counts")
    sensor_latency: int = values.field_like(SensorModel, "latency_steps")
    estimator: str = values.field_like(SensorModel, "estimator")

    def __post_init__(self) -> None:
        super().__post_init__()
        defaults = SimOptions.__dataclass_fields__
        changed = [
            f"--{name.replace('_', '-')}"
            for name in ("sensor_noise", "sensor_latency", "estimator")
            if getattr(self, name) != defaults[name].default
        ]
        if changed and not self.sensor_model:
            verb = "needs" if len(changed) == 1 else "need"
            raise values.BadValueError(f"{', '.join(changed)} {verb} --sensor-model")


class SimTarget:
    """B Furuta pendulums simulated in parallel with the CasADi model.

    Without a sensor model the controller sees the true state. With one, it sees the estimator's
    output from encoder angles that are quantized, noisy and ``latency_steps`` periods old.
    The soft arm limit and the voltage clamp stand between controller and motor
    (docs/architecture.md), acting on the state the controller sees, as they would on a rig.
    """

    name = "sim"
    paced = False
    Options = SimOptions

    def __init__(self, model: FurutaModel, dt: float, config: TargetConfig | None = None) -> None:
        self.model = model
        self.dt = float(dt)
        self.config = config or TargetConfig()
        self.options = values.parse(SimOptions, self.config.options, self.name, what="target")
        self.sensor = self.config.sensor_model
        if self.options.sensor_model:
            self.sensor = SensorModel(
                counts_per_rev=model.params.encoder_counts,
                noise_counts=self.options.sensor_noise,
                latency_steps=self.options.sensor_latency,
                estimator=self.options.estimator,
            )
        self.voltage_limit = min(self.config.voltage_limit, model.params.voltage_limit)
        self._rng = np.random.default_rng(self.config.seed)
        self.x = np.zeros((1, 4))
        self._u_last = np.zeros(1)
        self._estimate = self.x.copy()
        self._fresh = True

    # -- sensor model --------------------------------------------------------------------------
    def _measure(self) -> np.ndarray:
        s = self.sensor
        assert s is not None
        counts = self.x[:, :2] * (s.counts_per_rev / (2 * np.pi))
        if s.noise_counts > 0:
            counts = counts + self._rng.normal(0.0, s.noise_counts, size=counts.shape)
        return np.round(counts) * (2 * np.pi / s.counts_per_rev)

    def reset(self, x0: np.ndarray) -> np.ndarray:
        self.x = np.array(x0, dtype=float).reshape(-1, 4)
        n = self.x.shape[0]
        self._u_last = np.zeros(n)
        if self.sensor is None:
            self._estimate = self.x.copy()
        else:
            from ctrlbox.estimators import make_estimator

            options = {}
            if self.sensor.estimator == "kalman":
                # Tell the filter the measurement noise: quantization plus the simulated noise.
                step = 2 * np.pi / self.sensor.counts_per_rev
                options["angle_std"] = step * np.sqrt(1 / 12 + self.sensor.noise_counts**2)
            self._estimator = make_estimator(
                self.sensor.estimator, self.dt, batch_size=n, **options
            )
            first = self._measure()
            # Before the first sample arrives, the delay line holds the first measurement.
            self._delay = deque([first] * (self.sensor.latency_steps + 1))
            self._estimate = self._estimator.reset(self._delay[0])
        self._fresh = True
        return self.x.copy()

    def read(self) -> np.ndarray:
        if self.sensor is None:
            self._estimate = self.x.copy()
        elif not self._fresh:
            self._delay.append(self._measure())
            self._delay.popleft()
            self._estimate = self._estimator.update(self._delay[0], self._u_last)
        self._fresh = False
        return self._estimate

    def measured(self) -> np.ndarray | None:
        """(B, 2) angles, rad, the encoders read of the plant's state at the latest
        :meth:`read` (at :meth:`reset`, the first measurement): quantized and noisy, but taken
        before the latency delay, i.e. of the current state; None without a sensor model (or
        before the first reset)."""
        delay = getattr(self, "_delay", None)
        if self.sensor is None or delay is None:
            return None
        return delay[-1].copy()

    def write(self, u: np.ndarray) -> np.ndarray:
        """The soft arm limit and the clamp on the estimate the controller saw, then one period
        of the plant; returns the voltages applied."""
        u_motor = soft_arm_limit(self._estimate, u, self.voltage_limit)
        self.x = self.model.step_batch(self.x, u_motor, self.dt).copy()
        self._u_last = u_motor
        return u_motor

    def step(self, u: np.ndarray) -> Step:
        """:meth:`write`; the estimate of the new state comes from :meth:`read` with a sensor
        model (its noise drawn when read), at once without one."""
        u_motor = self.write(u)
        return Step(u_motor, self.x, None if self.sensor is not None else self.read())

    def stop(self) -> None:
        self._u_last = np.zeros_like(self._u_last)

    def close(self) -> None:
        pass
