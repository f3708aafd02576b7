"""The files the analysis reads back, checked before use: the grid's result files
(``RESULTS/BUDGET/CELL.json``), the probe files (``RESULTS/BUDGET/probes/CELL.json``), the rig
results (``RESULTS/rig/ROW.sSEED.json``), the datasets' statistics (``RESULTS/datasets/KEY.json``)
and ``RESULTS/latency.json``.

A file is read only if it is a regular file (after following symlinks) of at most
:data:`MAX_BYTES`, UTF-8 JSON, and of its schema: the keys its readers use, with their types,
numbers finite (a training loss may be NaN: a diverged run is a measurement) and in range, the
``format`` marker its writer puts in (required where every writer and every committed file has
it). Anything else raises :class:`DamagedFileError`, whose message names the file and what is wrong
with it; a path where nothing is reads as no file (None). Keys a writer adds later are ignored,
so older readers keep reading newer files; a ``format_version`` other than 1 is refused.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ctrlbox.analysis.records import PROBE_FORMAT, RESULT_FORMAT, RIG_FORMAT, STATS_FORMAT
from ctrlbox.learned.safe_read import UnusableFileError, read_file

if TYPE_CHECKING:
    from ctrlbox.analysis.experiment import Budget, Cell

MAX_BYTES = 64 << 20  # a result file is ~50 kB, a dataset's statistics up to ~200 kB
FORMAT_VERSION = 1


class DamagedFileError(ValueError):
    """A file is there but cannot be used: unreadable, not JSON, or not of its schema."""

    def __init__(self, path: str | os.PathLike, reason: str) -> None:
        self.path, self.reason = Path(path), reason
        super().__init__(f"{path}: {reason}")


class _SchemaError(Exception):
    """What is wrong where (raised by the checks, turned into DamagedFileError with the path)."""


Check = Callable[[Any, str], None]


# ---------------------------------------------------------------------- reading


def read_bytes(path: str | os.PathLike, max_bytes: int = MAX_BYTES) -> bytes | None:
    """The bytes of the regular file at ``path`` (symlinks followed); None where nothing is;
    :class:`DamagedFileError` for a folder, a device, a pipe, a dangling symlink, a symlink loop
    or a file over ``max_bytes`` (:func:`ctrlbox.learned.safe_read.read_file`)."""
    try:
        return read_file(path, max_bytes)
    except UnusableFileError as exc:
        raise DamagedFileError(path, exc.reason) from None


def read_json(path: str | os.PathLike, max_bytes: int = MAX_BYTES) -> Any:
    """The parsed JSON at ``path``; None when nothing is there; else
    :class:`DamagedFileError`."""
    data = read_bytes(path, max_bytes)
    if data is None:
        return None
    if not data.strip():
        raise DamagedFileError(path, "is empty")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise DamagedFileError(path, f"is not text (byte {exc.start} is not UTF-8)") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        short = exc.pos >= len(text.rstrip()) or exc.msg.startswith("Unterminated")
        cut = " (cut short?)" if short else ""
        raise DamagedFileError(
            path, f"is not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}{cut}"
        ) from None
    except RecursionError:
        raise DamagedFileError(path, "is not valid JSON: nested too deeply") from None


def checked(path: str | os.PathLike, schema: Check, data: Any) -> Any:
    """``data`` if it fits ``schema``; else :class:`DamagedFileError` naming ``path`` and the
    key."""
    try:
        schema(data, "")
    except _SchemaError as exc:
        raise DamagedFileError(path, str(exc)) from None
    return data


# ---------------------------------------------------------------------- checks


def _shown(value: Any) -> str:
    kinds = {bool: "a boolean", str: "a string", list: "a list", dict: "an object"}
    kinds.update({int: "an integer", float: "a number", type(None): "null"})
    text = (
        json.dumps(value) if not isinstance(value, float) or math.isfinite(value) else repr(value)
    )
    if len(text) > 40:
        text = text[:37] + "..."
    return f"{text} ({kinds.get(type(value), type(value).__name__)})"


def _at(where: str) -> str:
    return f"`{where}`" if where else "the file"


def text(value: Any, where: str) -> None:
    if not isinstance(value, str):
        raise _SchemaError(f"{_at(where)} is {_shown(value)}, not a string")


def equals(expected: Any) -> Check:
    def check(value: Any, where: str) -> None:
        if value != expected:
            raise _SchemaError(f"{_at(where)} is {_shown(value)}, not {json.dumps(expected)}")

    return check


def number(low: float | None = None, *, above: bool = False, high: float | None = None,
           finite: bool = True) -> Check:  # fmt: skip
    """A JSON number (not a boolean); finite unless ``finite=False``; ``>= low`` (``> low`` with
    ``above``) and ``<= high``."""

    def check(value: Any, where: str) -> None:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise _SchemaError(f"{_at(where)} is {_shown(value)}, not a number")
        if not math.isfinite(value):
            if finite:
                raise _SchemaError(f"{_at(where)} is {value}, not a finite number")
            return
        if low is not None and (value <= low if above else value < low):
            raise _SchemaError(f"{_at(where)} is {value}, must be {'>' if above else '>='} {low:g}")
        if high is not None and value > high:
            raise _SchemaError(f"{_at(where)} is {value}, must be <= {high:g}")

    return check


def integer(low: int | None = None) -> Check:
    def check(value: Any, where: str) -> None:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _SchemaError(f"{_at(where)} is {_shown(value)}, not an integer")
        if low is not None and value < low:
            raise _SchemaError(f"{_at(where)} is {value}, must be >= {low}")

    return check


def list_of(item: Check, min_len: int = 0) -> Check:
    def check(value: Any, where: str) -> None:
        if not isinstance(value, list):
            raise _SchemaError(f"{_at(where)} is {_shown(value)}, not a list")
        if len(value) < min_len:
            raise _SchemaError(f"{_at(where)} has {len(value)} entries, needs at least {min_len}")
        for i, v in enumerate(value):
            item(v, f"{where}[{i}]")

    return check


def obj(
    required: dict[str, Check] | None = None, optional: dict[str, Check] | None = None
) -> Check:
    """A JSON object with the ``required`` keys, and the ``optional`` ones checked where present
    (other keys are let through: a newer writer may add some)."""

    def check(value: Any, where: str) -> None:
        if not isinstance(value, dict):
            raise _SchemaError(f"{_at(where)} is {_shown(value)}, not an object")
        dot = f"{where}." if where else ""
        missing = [k for k in required or {} if k not in value]
        if missing:
            keys = ", ".join(f"`{dot}{k}`" for k in missing)
            raise _SchemaError(f"lacks {keys}" + (f" (in {_at(where)})" if where else ""))
        for k, sub in (required or {}).items():
            sub(value[k], dot + k)
        for k, sub in (optional or {}).items():
            if k in value:
                sub(value[k], dot + k)

    return check


def any_object(value: Any, where: str) -> None:
    obj()(value, where)


def _version(value: Any, where: str) -> None:
    if value != FORMAT_VERSION:
        raise _SchemaError(
            f"has format version {_shown(value)}; this ctrlbox reads version {FORMAT_VERSION} "
            "(a newer ctrlbox wrote it?)"
        )


# ---------------------------------------------------------------------- the schemas

SECONDS = number(0)
CELL = obj(
    {
        "id": text,
        "dataset": text,
        "task": text,
        "model": text,
        "compat": text,
        "seed": integer(0),
    },
    {"table": text, "model_options": any_object, "batch_size": integer(0)},
)
CURVE_ROW = obj(
    {
        "epoch": integer(1),
        "step": integer(0),
        "loss": number(finite=False),
        "return_mean": number(),
        "return_std": number(0),
    },
    {
        "loss_blocks": list_of(number(finite=False)),
        "train_seconds": SECONDS,
        "train_cpu_seconds": SECONDS,
        "eval_seconds": SECONDS,
        "steps_per_second": number(0),
        "precision": text,
    },
)
RESULT = obj(
    {
        "format": equals(RESULT_FORMAT),
        "cell": CELL,
        "budget": any_object,
        "dataset": obj({"id": text, "sha256": text}),
        "returns": list_of(number(), 1),
        "mean": number(),
        "std": number(0),
        "train_seconds": SECONDS,
        "train_cpu_seconds": SECONDS,
        "learning_curve": list_of(CURVE_ROW, 1),
        "code": obj({"git_commit": text}),
    },
    {
        "format_version": _version,
        "precision": text,
        "device": text,
        "eval_seconds": SECONDS,
        "steps_per_second": number(0),
        "finished": text,
        "wall_seconds_this_run": SECONDS,
    },
)


def same_length(schema: Check, first: str, second: str) -> Check:
    """``schema``, and the lists ``first`` and ``second`` of equal length (they are paired)."""

    def check(value: Any, where: str) -> None:
        schema(value, where)
        a, b = value[first], value[second]
        dot, tail = f"{where}." if where else "", ""
        if isinstance(a, dict):  # two modes: their returns are paired episode by episode
            a, b, tail = a["returns"], b["returns"], ".returns"
        if len(a) != len(b):
            raise _SchemaError(
                f"`{dot}{first}{tail}` has {len(a)} entries, `{dot}{second}{tail}` {len(b)}"
            )

    return check


EPISODE_PHASE = same_length(
    obj({"alpha": list_of(number()), "alpha_dot": list_of(number())}), "alpha", "alpha_dot"
)
PROBE_MODE = obj(
    {"returns": list_of(number(), 1), "mean": number(), "std": number(0), "wall_seconds": SECONDS},
    {"cpu_seconds": SECONDS},
)
PROBE_CELL = obj(
    {"dataset": text, "task": text, "model": text, "seed": integer(0)},
    {"id": text, "compat": text, "table": text, "model_options": any_object,
     "batch_size": integer(0)},
)  # fmt: skip
RIG_ROW = obj(
    {"row": text, "mean": number(), "std": number(0)},
    {
        "seed": integer(0),
        "cell": text,
        "order": integer(),
        "episodes": integer(1),
        "returns": list_of(number()),
        "steps": list_of(integer(0)),
        "deadline_misses": list_of(integer(0)),
        "missed_states": list_of(integer(0)),
        "load_average": list_of(number(0)),
        "command": text,
        "paper": text,
        "emulator": text,
        "finished": text,
    },
)
DATASET_STATS = obj(
    {
        "episodes": integer(1),
        "return_mean": number(),
        "return_std": number(0),
        "state_std": list_of(number(0), 1),
        "step_change_ratio": number(0),
        "fraction_beyond_1V": number(0, high=1),
    },
    {
        "id": text,
        "sha256": text,
        "task": text,
        "steps": integer(1),
        "return_max": number(),
        "occupied_cells": integer(0),
        "fraction_in_grid": number(0, high=1),
        "phase": list_of(EPISODE_PHASE),
    },
)
LATENCY = obj(
    {
        "rows": list_of(
            obj(
                {
                    "model": text,
                    "runtime": text,
                    "p50_ms": number(0, above=True),
                    "p99_ms": number(0, above=True),
                },
                {"calls": integer(1)},
            )
        )
    },
    {"machine": text, "date": text, "command": text},
)


def _with_format(schema: Check, fmt: str, required: bool) -> Check:
    def check(value: Any, where: str) -> None:
        if isinstance(value, dict) and (required or "format" in value):
            equals(fmt)(value.get("format"), "format")
        schema(value, where)

    return check


# ---------------------------------------------------------------------- the readers


def load_result(path: str | os.PathLike) -> dict[str, Any] | None:
    """The grid result at ``path`` (``RESULTS/BUDGET/CELL.json``), None where there is none;
    :class:`DamagedFileError` for anything else, also for a result of another cell than the file's
    name says (a file copied over another)."""
    data = read_json(path)
    if data is None:
        return None
    if isinstance(data, dict) and "format" in data and data["format"] != RESULT_FORMAT:
        raise DamagedFileError(
            path, f"is not a ctrlbox grid result (format {_shown(data['format'])})"
        )
    checked(path, RESULT, data)
    stem = Path(path).name.removesuffix(".json")
    if data["cell"]["id"] != stem:
        raise DamagedFileError(
            path, f"holds the result of cell {data['cell']['id']!r}, not of {stem!r} (copied?)"
        )
    return data


def load_probe(path: str | os.PathLike) -> dict[str, Any] | None:

    schema = obj(
        {"cell": PROBE_CELL},
        {
            "best_return": number(),
            "phase": list_of(EPISODE_PHASE),
            "rtg": list_of(obj({"target_return": number(), "mean": number()}, {"std": number(0)})),
            "streaming": same_length(
                obj({"window": PROBE_MODE, "streaming": PROBE_MODE}), "window", "streaming"
            ),
        },
    )
    data = read_json(path)
    return None if data is None else checked(path, _with_format(schema, PROBE_FORMAT, False), data)


def load_rig(path: str | os.PathLike) -> dict[str, Any] | None:

    data = read_json(path)
    return None if data is None else checked(path, _with_format(RIG_ROW, RIG_FORMAT, True), data)


def load_dataset_stats(path: str | os.PathLike) -> dict[str, Any] | None:

    data = read_json(path)
    schema = _with_format(DATASET_STATS, STATS_FORMAT, False)
    return None if data is None else checked(path, schema, data)


def load_latency(path: str | os.PathLike) -> dict[str, Any] | None:
    data = read_json(path)
    return None if data is None else checked(path, LATENCY, data)


def run_folder(budget: Budget, precision: str = "fp32") -> str:
    """``BUDGET``, or ``BUDGET-PRECISION`` for a precision other than fp32: a cell trained in
    bf16 is another measurement than the same cell in fp32, and gets its own file."""
    return budget.name if precision == "fp32" else f"{budget.name}-{precision}"


def result_path(results: Path, budget: Budget, cell: Cell, precision: str = "fp32") -> Path:
    return results / run_folder(budget, precision) / f"{cell.id}.json"
