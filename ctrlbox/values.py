"""One way to check a value: ranged, finite, shaped fields of the project's option records.

Every record of options (a controller's, a target's, a model's, training's, the grid's budgets)
declares each field's range once, on the field, with :func:`field`; its ``__post_init__`` calls
:func:`validate`, and :func:`parse` builds the record from a command line's strings. A command
line flag that is not a record's field is checked with :func:`check` (the CLI turns the error
into its one ``error:`` line). Arrays come through :func:`as_rows`.

The rule of a number: finite (NaN and infinities are refused unless ``high`` is ``inf``), at
least ``low`` (more than it with ``low_open``), at most ``high`` (less with ``high_open``), a
whole number where the field is an ``int``. A tuple field checks each item and, with ``size``,
its length. A string field may name its ``choices``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import MISSING, dataclass
from typing import Any

import numpy as np


class BadValueError(ValueError):
    """A value that breaks its field's rule, or an unknown option; the message is one line that
    says whose value it is, what it must be and what it was."""


@dataclass(frozen=True)
class Rule:
    """What a value must be (see the module docstring)."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple[Any, ...] | None = None
    size: int | None = None
    unit: str = ""

    def describe(self) -> str:
        """The rule in words: ``in (0, 180)``, ``>= 0``, ``one of fp32, bf16``."""
        if self.choices is not None:
            return "one of " + ", ".join(str(c) for c in self.choices)
        if self.low is None and self.high is None:
            return "a finite number"
        unit = f" {self.unit}" if self.unit else ""
        if self.high is None or self.high == math.inf:
            return f"{'>' if self.low_open else '>='} {self.low:g}{unit}"
        if self.low is None:
            return f"{'<' if self.high_open else '<='} {self.high:g}{unit}"
        left, right = "(" if self.low_open else "[", ")" if self.high_open else "]"
        return f"in {left}{self.low:g}, {self.high:g}{right}{unit}"

    def problem(self, value: Any) -> str | None:
        """Why ``value`` breaks the rule (``must be ..., got ...``), or None."""
        if isinstance(value, tuple | list):
            if self.size is not None and len(value) != self.size:
                return f"needs {self.size} values, got {len(value)}"
            for item in value:
                bad = self.problem(item)
                if bad:
                    return bad
            return None
        if self.choices is not None:
            return None if value in self.choices else f"must be {self.describe()}, got {value!r}"
        if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
            return None
        value = float(value)
        infinite_ok = self.high == math.inf and not self.high_open
        if math.isnan(value) or (math.isinf(value) and not (infinite_ok and value > 0)):
            return f"must be a finite number, got {value!r}"
        too_low = self.low is not None and (
            value <= self.low if self.low_open else value < self.low
        )
        too_high = self.high is not None and (
            value >= self.high if self.high_open else value > self.high
        )
        return f"must be {self.describe()}, got {value:g}" if too_low or too_high else None


def field(
    default: Any = MISSING,
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = False,
    high_open: bool = False,
    choices: tuple[Any, ...] | None = None,
    size: int | None = None,
    unit: str = "",
    default_factory: Any = MISSING,
) -> Any:
    """A dataclass field with its rule (in ``[low, high]``, or one of ``choices``; ``unit`` is
    for messages); the record's ``__post_init__`` checks it with :func:`validate`, :func:`parse`
    before building it."""
    rule = Rule(low, high, low_open, high_open, tuple(choices) if choices else None, size, unit)
    return dataclasses.field(
        default=default, default_factory=default_factory, metadata={"ctrlbox": rule}
    )


def field_like(record: type, name: str) -> Any:
    """A field with the default and the rule of ``record``'s field ``name``: an option that sets
    that field keeps its range in one place."""
    f = record.__dataclass_fields__[name]
    return dataclasses.field(
        default=f.default, default_factory=f.default_factory, metadata=f.metadata
    )


def rule_of(record: Any, name: str) -> Rule:
    """The rule of field ``name`` of a dataclass (a class or an instance); a field without one
    gets the rule that every number has (finite)."""
    for f in dataclasses.fields(record):
        if f.name == name:
            return f.metadata.get("ctrlbox", Rule())
    raise KeyError(name)


def check(value: Any, name: str, rule: Rule | None = None, **bounds: Any) -> Any:
    """Raise :class:`BadValueError` (``NAME must be ..., got ...``) unless ``value`` keeps ``rule``
    (or the rule that ``bounds``, :func:`field`'s keywords, make); None passes. Returns
    ``value``."""
    if value is None:
        return value
    bad = (rule or Rule(**bounds)).problem(value)
    if bad:
        raise BadValueError(f"{name} {bad}")
    return value


def validate(record: Any, what: str = "") -> None:
    """Check every field of a dataclass instance against its rule (every number for being
    finite); the first that breaks it raises :class:`BadValueError` naming it."""
    for f in dataclasses.fields(record):
        value = getattr(record, f.name)
        check(value, f"{what}{f.name}", f.metadata.get("ctrlbox", Rule()))


class Checked:
    """Base of an option record (a dataclass): building one validates its fields (subclasses
    with their own ``__post_init__`` call ``super().__post_init__()``)."""

    def __post_init__(self) -> None:
        validate(self)


# The words a boolean option takes on the command line (``-o KEY=WORD``), case-insensitive.
BOOL_WORDS = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}


def convert(value: Any, default: Any, name: str) -> Any:
    """A command line's string as the type of ``default`` (``"1,2,3"`` for a tuple); other values
    as they are."""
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
        raise BadValueError(f"{name} expects {type(default).__name__}, got {value!r}") from None


def parse(
    record_cls: type,
    raw: dict[str, Any],
    owner: str,
    what: str = "controller",
    error: type[BadValueError] = BadValueError,
    label: Any = None,
) -> Any:
    """Build ``record_cls`` from keyword values, converting strings (see :func:`convert`).

    Unknown keys raise ``error`` listing the valid ones; so does a value that breaks its field's
    rule, and whatever the record's own ``__post_init__`` refuses. ``what`` and ``owner`` name the
    record in messages (``option 'R' of controller 'lqr' must be > 0, got 0``); ``label(key)``,
    where given, names a value instead (a command line's flag: ``--sensor-noise``).
    """
    if not dataclasses.is_dataclass(record_cls):
        if raw:
            raise error(f"{what} {owner!r} takes no options; got {', '.join(raw)}")
        return None
    fields = {f.name: f for f in dataclasses.fields(record_cls)}
    values: dict[str, Any] = {}
    for key, value in raw.items():
        if key not in fields:
            valid = ", ".join(fields) or "none"
            raise error(f"unknown option {key!r} for {what} {owner!r}; valid options: {valid}")
        name = label(key) if label else f"option {key!r} of {what} {owner!r}"
        try:
            default = _default(fields[key])
            values[key] = convert(value, default, name)
            check(values[key], name, fields[key].metadata.get("ctrlbox", Rule()))
        except BadValueError as exc:
            raise error(str(exc)) from None
    try:
        return record_cls(**values)
    except (TypeError, ValueError) as exc:
        raise error(f"invalid options for {what} {owner!r}: {exc}") from exc


def _default(f: dataclasses.Field) -> Any:
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    return None


def as_rows(x: Any, width: int, name: str = "state", error: type[ValueError] = BadValueError):
    """View a vector or a batch of vectors as a float array (B, ``width``), refusing other
    shapes with ``error`` (``state must have shape (4,) or (B, 4), got (3,)``)."""
    x = np.asarray(x, dtype=float)
    rows = x[None, :] if x.ndim == 1 else x
    if rows.ndim != 2 or rows.shape[1] != width:
        raise error(f"{name} must have shape ({width},) or (B, {width}), got {x.shape}")
    return rows
