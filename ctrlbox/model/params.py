"""Physical parameters of a Furuta pendulum rig, as frozen dataclasses with named presets."""

from __future__ import annotations

import dataclasses
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import ctrlbox.values as values

# The most a parameter file may hold (a few dozen lines are all it needs).
MAX_PARAMS_BYTES = 64 * 1024
# What --params takes, said once for every command that has it.
PARAMS_HELP = (
    "Plant parameters: a preset (paper, quanser) or a TOML file of them "
    "(rig.toml: Mp = 0.030, Cr = 0.002, ...)."
)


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
    Cr, Cp : Coulomb (dry) friction torque of the arm and of the pendulum, N·m; 0 (the default)
        for none. The model's law is smooth, ``C · tanh(ω / coulomb_speed)``, so that the
        integrators and the linearization stay differentiable.
    coulomb_speed : the smooth law's width, rad/s: below it the friction grows like a viscous
        damping ``C / coulomb_speed``, above it the torque is ``±C`` to within 4 % (at 2×).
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
    Cr: float = values.field(0.0, 0.0, 1.0)
    Cp: float = values.field(0.0, 0.0, 1.0)
    coulomb_speed: float = values.field(0.01, 1e-6, 100.0)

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
    def preset(cls, name: str | os.PathLike) -> FurutaParams:
        """A named preset (``paper``, the default; ``quanser``, Quanser's damping), or a rig's own
        parameters from a TOML file (``rig.toml``, see :meth:`from_toml`): what ``--params`` of
        every command takes."""
        text = str(name)
        if text in cls.PRESETS:
            return cls(**cls.PRESETS[text])
        if text.endswith(".toml"):
            return cls.from_toml(text)
        raise ValueError(
            f"unknown preset {text!r}; valid presets: {', '.join(cls.PRESETS)}, or a .toml file "
            "of parameters (e.g. rig.toml holding Mp = 0.030)"
        )

    @classmethod
    def from_toml(cls, path: str | os.PathLike) -> FurutaParams:
        """Parameters from a TOML file: any fields (``Mp = 0.030``, SI units), the others from the
        ``base`` preset (``base = "quanser"``; default ``paper``). An unknown field, a value that
        is not a number, and a non-physical one (a negative mass) are refused with the file's
        line; the inertias Jr and Jp follow the masses and lengths unless given."""
        from ctrlbox.tomlfile import read_toml

        path = Path(path)
        raw, lines = read_toml(path, "parameter file", max_bytes=MAX_PARAMS_BYTES)

        def where(key: str) -> str:
            for number, line in enumerate(lines, 1):
                if re.match(rf"\s*{re.escape(key)}\s*=", line):
                    return f"{path}:{number}"
            return str(path)

        base = raw.pop("base", "paper")
        if base not in cls.PRESETS:
            raise ValueError(
                f"{where('base')}: unknown base preset {base!r}; valid: {', '.join(cls.PRESETS)}"
            )
        fields = {f.name: f for f in dataclasses.fields(cls)}
        for key, value in raw.items():
            if key not in fields:
                raise ValueError(
                    f"{where(key)}: unknown parameter {key!r}; valid: base, {', '.join(fields)}"
                )
            whole = fields[key].type in ("int", int)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{where(key)}: {key} must be a number, got {value!r}")
            if whole and value != int(value):
                raise ValueError(f"{where(key)}: {key} must be a whole number, got {value!r}")
            bad = values.rule_of(cls, key).problem(value)
            if bad:
                raise ValueError(f"{where(key)}: {key} {bad}")
        return cls(**{**cls.PRESETS[base], **raw})

    def to_toml(self) -> str:
        """The parameters as a TOML file :meth:`from_toml` reads back (every field)."""
        rows = [f"{f.name} = {getattr(self, f.name)!r}" for f in dataclasses.fields(self)]
        return "# ctrlbox FurutaParams (SI units)\n" + "\n".join(rows) + "\n"

    def replace(self, **changes: float) -> FurutaParams:
        """A copy with some fields changed; derived inertias are kept unless given."""
        return dataclasses.replace(self, **changes)

    # Lumped coefficients of the equations of motion (docs/architecture.md, "Plant").
    @property
    def coefficients(self) -> tuple[float, float, float, float, float]:
        """``(c0, c1, c2, c3, c4)`` of the equations of motion."""
        return lumped_coefficients(self)


def lumped_coefficients(p: Any) -> tuple[Any, Any, Any, Any, Any]:
    """``(c0, c1, c2, c3, c4)`` of the equations of motion from any object with the fields
    ``Jr, Jp, Mp, Lr, Lp, g``: FurutaParams, or CasADi symbols of them (identification)."""
    c0 = p.Jr + p.Mp * p.Lr**2
    c1 = p.Mp * p.Lp**2 / 4.0
    c2 = p.Mp * p.Lp * p.Lr / 2.0
    c3 = p.Jp + c1
    c4 = p.Mp * p.Lp * p.g / 2.0
    return c0, c1, c2, c3, c4
