"""PD stabilizer about the upright equilibrium."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

import ctrlbox.values as values
from ctrlbox.controllers.base import (
    ControlContext,
    ControllerBase,
    ControllerError,
    as_batch,
    upright_error,
)

PD_PRESETS: dict[str, tuple[float, float, float, float]] = {
    "paper": (-1.0, 20.0, -0.5, 1.25),  # the paper's simulation
    "quanser": (-2.0, 35.0, -1.5, 3.0),  # Quanser's published gains
}


@dataclass(frozen=True)
class PDOptions(values.Checked):
    """Options of :class:`PDController`.

    gains : K = (k_theta V/rad, k_alpha V/rad, k_theta_dot V·s/rad, k_alpha_dot V·s/rad);
        empty means the preset's gains.
    preset : ``paper`` (K = [−1, 20, −0.5, 1.25]) or ``quanser`` (K = [−2, 35, −1.5, 3]).
    """

    gains: tuple[float, ...] = values.field(())  # any sign; finite
    preset: str = values.field("paper", choices=tuple(PD_PRESETS))


class PDController(ControllerBase):
    """PD state feedback about upright, ``u = −K (x − x_ref)``.

    Law
    ---
    ``u = −K · (θ, α − π, θ̇, α̇)`` with ``α − π`` wrapped to (−π, π]. Valid near upright (within
    about 20° of it); use it as the stabilizer of a handover.

    Options
    -------
    See :class:`PDOptions`. The paper's gains are the default; Quanser's are a preset.
    """

    name: ClassVar[str] = "pd"
    Options: ClassVar[type] = PDOptions
    # It holds the pendulum near upright and cannot swing it up (`ctrlbox run` warns when it
    # starts a swing-up episode).
    stabilizer_only: ClassVar[bool] = True

    def __init__(self, ctx: ControlContext, **options: object) -> None:
        super().__init__(ctx, **options)
        opts: PDOptions = self.options
        gains = opts.gains or PD_PRESETS[opts.preset]
        if len(gains) != 4:
            raise ControllerError(f"pd gains need 4 values (θ, α, θ̇, α̇), got {len(gains)}")
        # u = -K e and the paper's K has negative θ gains: sign convention of docs/architecture.md.
        self.K = np.asarray(gains, dtype=float)

    def __call__(self, x: np.ndarray, reward: np.ndarray | None = None) -> np.ndarray:
        return -(upright_error(as_batch(x)) @ self.K)
