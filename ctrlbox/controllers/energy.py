"""Energy-based swing-up (Åström & Furuta)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

import ctrlbox.values as values
from ctrlbox.controllers.base import ControlContext, ControllerBase, as_batch


@dataclass(frozen=True)
class EnergyOptions(values.Checked):
    """Options of :class:`EnergySwingUp`.

    Er : reference energy, J (the upright energy is Mp g Lp ≈ 0.030 J for the default rig).
    mu : energy gain, m/s² per J.
    a_max : saturation of the commanded arm-tip acceleration, m/s².
    """

    Er: float = values.field(0.035, 0.0)
    mu: float = values.field(70.0, 0.0)
    a_max: float = values.field(7.0, 0.0, low_open=True)


class EnergySwingUp(ControllerBase):
    """Energy swing-up: pump the pendulum's energy to the upright value.

    Law
    ---
    ``E = ½ Jp α̇² + ½ Mp g Lp (1 − cos α)``,
    ``u = (Rm/km) Mr Lr · sat_a_max(μ (E − Er) sign(α̇ cos α))`` (α = 0 hanging).
    At rest (sign 0) it kicks as if sign = +1, so it starts from a pendulum hanging still.
    With Er = 0.035 J, μ = 70, a_max = 7 m/s² it swings the simulated rig up in about 1 s. It does
    not stabilize: compose it with a stabilizer through the handover supervisor.
    """

    name: ClassVar[str] = "energy"
    Options: ClassVar[type] = EnergyOptions

    def __init__(self, ctx: ControlContext, **options: object) -> None:
        super().__init__(ctx, **options)
        p = ctx.model.params
        self._gain = p.Rm / p.km * p.Mr * p.Lr

    def pendulum_energy(self, x: np.ndarray) -> np.ndarray:
        """E = ½ Jp α̇² + ½ Mp g Lp (1 − cos α) of states (B, 4), J."""
        p = self.ctx.model.params
        return 0.5 * p.Jp * x[:, 3] ** 2 + 0.5 * p.Mp * p.g * p.Lp * (1 - np.cos(x[:, 1]))

    def __call__(self, x: np.ndarray, reward: np.ndarray | None = None) -> np.ndarray:
        x = as_batch(x)
        o: EnergyOptions = self.options
        direction = np.sign(x[:, 3] * np.cos(x[:, 1]))
        # At exact rest (e.g. quantized encoders that have not moved yet) sign() is 0 and the law
        # would never start: kick in the positive direction instead.
        direction[direction == 0] = 1.0
        accel = o.mu * (self.pendulum_energy(x) - o.Er) * direction
        # np.minimum/np.maximum: the same as np.clip at a fraction of its per-call overhead.
        return self._gain * np.maximum(np.minimum(accel, o.a_max), -o.a_max)
