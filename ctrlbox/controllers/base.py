"""The controller protocol shared by classical and learned controllers, and its options.

A controller is reset before an episode and then called once per control step with a batch of
state estimates ``x`` of shape (B, 4) (B parallel episodes; B = 1 on hardware) and the reward of
the previous step (used by return-conditioned policies). It returns the voltages, shape (B,).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

from ctrlbox.model import FurutaModel


class ControllerError(ValueError):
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

    Subclasses set ``Options`` (a dataclass whose defaults are the published values) and implement
    :meth:`__call__`; they may override :meth:`reset`.
    """

    name: ClassVar[str] = "base"
    Options: ClassVar[type] = object

    def __init__(self, ctx: ControlContext, **options: Any) -> None:
        self.ctx = ctx
        self.options = parse_options(self.Options, options, self.name)

    def reset(self, batch_size: int = 1) -> None:
        pass

    def __call__(self, x: np.ndarray, reward: np.ndarray | None = None) -> np.ndarray:
        raise NotImplementedError


def bounded(
    default: Any,
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = False,
    choices: tuple[str, ...] | None = None,
) -> Any:
    """A dataclass field whose value :func:`parse_options` checks: in ``[low, high]`` (``(low,
    high]`` with ``low_open``) or one of ``choices``. Use it in an ``Options`` dataclass."""
    meta = {"low": low, "high": high, "low_open": low_open, "choices": choices}
    return dataclasses.field(default=default, metadata={"ctrlbox": meta})


def parse_options(
    options_cls: type, raw: dict[str, Any], owner: str, what: str = "controller"
) -> Any:
    """Build ``options_cls`` from keyword values, converting strings (``"1,2,3"`` for lists).

    Unknown keys raise :class:`ControllerError` listing the valid ones. Every number is checked
    where it is parsed: NaN and infinities are refused, and a field declared with :func:`bounded`
    must lie in its range (or among its choices). ``what`` names the owner in messages
    (``controller``, ``target``, ...).
    """
    if not dataclasses.is_dataclass(options_cls):
        if raw:
            raise ControllerError(f"{what} {owner!r} takes no options; got {', '.join(raw)}")
        return None
    fields = {f.name: f for f in dataclasses.fields(options_cls)}
    values: dict[str, Any] = {}
    for key, value in raw.items():
        if key not in fields:
            valid = ", ".join(fields) or "none"
            raise ControllerError(
                f"unknown option {key!r} for {what} {owner!r}; valid options: {valid}"
            )
        default = getattr(options_cls(), key)
        values[key] = _convert(value, default, key, f"{what} {owner!r}")
        _check_value(values[key], fields[key], f"option {key!r} of {what} {owner!r}")
    try:
        return options_cls(**values)
    except (TypeError, ValueError) as exc:
        raise ControllerError(f"invalid options for {what} {owner!r}: {exc}") from exc


def check_number(
    value: float,
    name: str,
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = False,
) -> None:
    """Raise :class:`ControllerError` unless ``value`` is finite and in ``[low, high]``
    (``(low, high]`` with ``low_open``); ``name`` says whose value it is in the message."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return
    if not math.isfinite(value):
        raise ControllerError(f"{name} must be a finite number, got {value!r}")
    too_low = low is not None and (value <= low if low_open else value < low)
    too_high = high is not None and value > high
    if too_low or too_high:
        if high is None:
            rule = f"{'>' if low_open else '>='} {low:g}"
        elif low is None:
            rule = f"<= {high:g}"
        else:
            rule = f"in {'(' if low_open else '['}{low:g}, {high:g}]"
        raise ControllerError(f"{name} must be {rule}, got {value!r}")


def _check_value(value: Any, field: dataclasses.Field, name: str) -> None:
    rule = field.metadata.get("ctrlbox", {})
    choices = rule.get("choices")
    if choices is not None and value not in choices:
        raise ControllerError(f"{name} must be one of {', '.join(choices)}, got {value!r}")
    items = value if isinstance(value, tuple) else (value,)
    for item in items:
        check_number(
            item, name, rule.get("low"), rule.get("high"), low_open=rule.get("low_open", False)
        )


# The words a boolean option takes on the command line (``-o KEY=WORD``), case-insensitive.
BOOL_WORDS = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}


def _convert(value: Any, default: Any, key: str, owner: str) -> Any:
    if not isinstance(value, str):
        return value
    try:
        if isinstance(default, bool):
            if value.lower() not in BOOL_WORDS:
                raise ValueError(value)
            return BOOL_WORDS[value.lower()]
        if isinstance(default, int):
            return int(value)
        if isinstance(default, float):
            return float(value)
        if isinstance(default, tuple):
            return tuple(float(v) for v in value.replace(";", ",").split(",") if v.strip())
        return value
    except ValueError:
        raise ControllerError(
            f"option {key!r} of {owner} expects {type(default).__name__}, got {value!r}"
        ) from None


def as_batch(x: np.ndarray) -> np.ndarray:
    """View a state or batch of states as (B, 4), refusing other shapes."""
    x = np.asarray(x, dtype=float)
    if x.ndim == 1:
        x = x[None, :]
    if x.ndim != 2 or x.shape[1] != 4:
        raise ControllerError(f"state must have shape (4,) or (B, 4), got {x.shape}")
    return x


def upright_error(x: np.ndarray) -> np.ndarray:
    """State error from the upright equilibrium, with ``alpha − π`` wrapped to (−π, π]."""
    e = x.copy()
    e[:, 1] = np.mod(x[:, 1], 2 * np.pi) - np.pi
    return e
