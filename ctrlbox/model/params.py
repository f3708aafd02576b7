"""Physical parameters of a Furuta pendulum rig, as frozen dataclasses with named presets."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar

from ctrlbox import values


def _positive(default: float | None) -> float:
    """A physical constant: finite and > 0."""
    return values.field(default, 0.0, low_open=True)


@dataclass(frozen=True)
class FurutaParams(values.Checked):
    """Parameters of a Furuta pendulum driven by a DC motor (SI units).

    The default values are the ones the paper's simulation used: the Quanser Qube-Servo 2 with
    identified (small) damping. ``FurutaParams.preset("quanser")`` has Quanser's original damping.

    Parameters
    ----------
    g : gravity, m/s².
    Rm : motor terminal resistance, Ω.
    km : motor back-EMF / torque constant, V·s/rad (= N·m/A).
    Mr, Lr : rotary arm mass (kg) and length (m); the arm pivots at its centre.
    Dr : viscous damping of the arm, N·m·s/rad.
    Mp, Lp : pendulum mass (kg) and length (m); the pendulum pivots at one end.
    Dp : viscous damping of the pendulum, N·m·s/rad.
    Jr, Jp : moments of inertia about the centre of mass, kg·m² (default: thin rods, M·L²/12).
    voltage_limit : amplifier saturation, V.
    encoder_counts : encoder resolution, counts per revolution (both joints).
    """

    g: float = _positive(9.81)
    Rm: float = _positive(8.4)
    km: float = values.field(0.042, 0.0)
    Mr: float = _positive(0.095)
    Lr: float = _positive(0.085)
    Dr: float = values.field(5e-6, 0.0)
    Mp: float = _positive(0.024)
    Lp: float = _positive(0.129)
    Dp: float = values.field(1e-6, 0.0)
    Jr: float = _positive(None)  # type: ignore[assignment]
    Jp: float = _positive(None)  # type: ignore[assignment]
    voltage_limit: float = _positive(5.0)
    encoder_counts: int = values.field(2048, 4, 2**24)

    PRESETS: ClassVar[dict[str, dict[str, float]]] = {
        "paper": {},
        "quanser": {"Dr": 0.0015, "Dp": 0.0005},
    }

    def __post_init__(self) -> None:
        if self.Jr is None:
            object.__setattr__(self, "Jr", self.Mr * self.Lr**2 / 12.0)
        if self.Jp is None:
            object.__setattr__(self, "Jp", self.Mp * self.Lp**2 / 12.0)
        super().__post_init__()

    @classmethod
    def preset(cls, name: str) -> FurutaParams:
        """Return a named preset (``paper`` is the default, ``quanser`` has Quanser's damping)."""
        if name not in cls.PRESETS:
            raise ValueError(f"unknown preset {name!r}; valid presets: {', '.join(cls.PRESETS)}")
        return cls(**cls.PRESETS[name])

    def replace(self, **changes: float) -> FurutaParams:
        """A copy with some fields changed; derived inertias are kept unless given."""
        return dataclasses.replace(self, **changes)

    # Lumped coefficients of the equations of motion (docs/architecture.md, "Plant").
    @property
    def coefficients(self) -> tuple[float, float, float, float, float]:
        """``(c0, c1, c2, c3, c4)`` of the equations of motion."""
        c0 = self.Jr + self.Mp * self.Lr**2
        c1 = self.Mp * self.Lp**2 / 4.0
        c2 = self.Mp * self.Lp * self.Lr / 2.0
        c3 = self.Jp + c1
        c4 = self.Mp * self.Lp * self.g / 2.0
        return c0, c1, c2, c3, c4
