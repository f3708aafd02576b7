"""What the command line shares and prints: errors, KEY=VALUE options, the progress bar, the
run summary table. Plugin commands (``ctrlbox.hw``, ``ctrlbox.learned``) use these too."""

from __future__ import annotations

import math
import os
import signal
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from enum import StrEnum
from typing import Annotated, NoReturn

import typer
from rich.console import Console

import ctrlbox.values as values
from ctrlbox.tasks import TASKS


def make_console(stderr: bool = False) -> Console:
    """A rich console that, printing to a pipe or file, never wraps a message mid-line.

    Off a terminal rich would wrap at 80 columns, which cuts a log line (and a grep for it) in
    two; ``soft_wrap`` leaves the line whole there. On a terminal rich wraps at its width, and so
    it does where ``COLUMNS`` asks for a width explicitly.
    """
    console = Console(stderr=stderr)
    if not console.is_terminal and "COLUMNS" not in os.environ:
        console.soft_wrap = True
    return console


err_console = make_console(stderr=True)


# Every registered task, so that each command's --task accepts (and its --help lists) them all.
TaskName = StrEnum("TaskName", {name: name for name in TASKS})

# The --json flag of every command that ends with a summary (run, eval, excite, collect).
JsonSummary = Annotated[
    bool, typer.Option("--json", help="Print the summary as JSON on the last line of stdout.")
]


def fail(message: str, code: int = 2) -> NoReturn:
    """Print an error (what went wrong and what to do) and exit with ``code``.

    The error is one line whatever the width (a terminal folds it on screen): a log or a grep
    sees it whole, with the paths in it.
    """
    err_console.print(f"[bold red]error:[/] {message}", soft_wrap=True)
    raise typer.Exit(code)


def check_number(
    value: float | None,
    flag: str,
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = False,
    rule: values.Rule | None = None,
) -> None:
    """Fail (exit 2) unless ``value`` is None or keeps ``rule`` (an option record's field's:
    :func:`ctrlbox.values.rule_of`) or else the bounds given: finite, in ``[low, high]`` (``(low,
    high]`` with ``low_open``). Typer's ranges let NaN and infinity through."""
    try:
        values.check(value, flag, rule, low=low, high=high, low_open=low_open)
    except values.BadValueError as exc:
        fail(str(exc))


def flag_names(record: type) -> list[str]:
    """The command-line flags of an option record's fields: ``--sensor-noise`` for
    ``sensor_noise``."""
    import dataclasses

    return ["--" + f.name.replace("_", "-") for f in dataclasses.fields(record)]


def parse_flags(
    args: list[str], record: type | None, owner: str, command: str = "ctrlbox run"
) -> dict[str, str]:
    """The flags in ``args`` that set fields of ``record`` (``--name VALUE``, ``--name=VALUE``; a
    boolean field also ``--name`` and ``--no-name``) as ``{field: text}``, for
    :func:`ctrlbox.values.parse`. Anything else fails in one line that lists the valid flags."""
    import dataclasses

    fields = {f.name: f for f in dataclasses.fields(record)} if record else {}
    valid = ", ".join(flag_names(record)) if record else "none"
    out: dict[str, str] = {}
    i = 0
    while i < len(args):
        token = args[i]
        name, sep, value = token.partition("=")
        key = name[2:].replace("-", "_") if name.startswith("--") else ""
        negated = key.startswith("no_") and key[3:] in fields
        if negated:
            key = key[3:]
        if key not in fields:
            fail(
                f"no such option {name!r}: not an option of {owner} (its options: {valid}) nor "
                f"of the command (see '{command} --help')"
            )
        is_bool = isinstance(fields[key].default, bool)
        if negated or (is_bool and not sep):
            out[key] = "false" if negated else "true"
        elif sep:
            out[key] = value
        elif i + 1 < len(args):
            i += 1
            out[key] = args[i]
        else:
            fail(f"{name} needs a value")
        i += 1
    return out


def parse_kv(items: list[str] | None, flag: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            fail(f"{flag} expects KEY=VALUE, got {item!r} (e.g. {flag} Q=10,1,0.1,0.1)")
        out[key.strip()] = value.strip()
    return out


def exit_on_sigterm() -> list[int]:
    """Turn SIGTERM into the Ctrl-C path (zero command, summary); the list records the signal.

    SIGINT gets Python's Ctrl-C handler even where the parent left it ignored (a process started
    in the background of a non-interactive shell inherits SIGINT ignored, and Python then
    installs none): ``kill -INT`` stops a run the same way wherever it was started.
    """
    got: list[int] = []

    def handler(signum: int, frame: object) -> None:
        got.append(signum)
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    return got


PROGRESS_STEP_PERCENT = 10  # off a terminal, a line each time this much more is done
PROGRESS_QUIET_S = 5.0  # ... once the work has taken this long (short jobs print nothing)
# Off a terminal, a bar given ``every_s`` also prints a line when this long passed since the last
# one; CTRLBOX_PROGRESS_EVERY_S sets it for every such bar (e.g. 60 for a sparser log).
PROGRESS_EVERY_ENV = "CTRLBOX_PROGRESS_EVERY_S"


def duration(seconds: float) -> str:
    """``seconds`` as a person reads them: ``42 s``, ``7 min 05 s``, ``2 h 03 min``."""
    if not math.isfinite(seconds):
        return "?"
    s = max(0, round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


class _Pace:
    """Rate and time left of a job of ``total`` units, measured from its first update (a resumed
    job counts only what it does now); with ``part`` = (name, size), also where in its current
    part (an epoch) the job is and that part's time left, at the rate measured since it began."""

    def __init__(self, total: int, rate: str | None, part: tuple[str, int] | None) -> None:
        self.total, self.unit, self.part = total, rate, part
        self.t0 = 0.0
        self.n0: int | None = None  # units done at the first update
        self.index = -1  # the part the last update was in
        self.part_t0, self.part_n0 = 0.0, 0

    def update(self, completed: int, now: float) -> None:
        if self.n0 is None:
            self.t0, self.n0 = now, completed
        if self.part:
            index = max(0, completed - 1) // max(self.part[1], 1)
            if index != self.index:  # a part begins: its pace is measured from here
                self.index, self.part_t0, self.part_n0 = index, now, completed

    def pieces(self, completed: int, now: float) -> tuple[list[str], list[str]]:
        """(where and how fast, time left): ``["epoch 1/2 at 312/3000", "6.1 steps/s"]`` and
        ``["epoch ~7 min 40 s left", "run ~25 min 10 s left"]``; a piece not yet measurable is
        left out."""
        if self.n0 is None:
            return [], []
        done = completed - self.n0
        rate = done / (now - self.t0) if now > self.t0 and done > 0 else 0.0
        where, left = [], []
        part_rate = rate
        if self.part:
            name, size = self.part
            parts = -(-self.total // max(size, 1))
            where.append(
                f"{name} {self.index + 1}/{parts} at {completed - self.index * size}/{size}"
            )
            part_done = completed - self.part_n0
            if now > self.part_t0 and part_done > 0:
                part_rate = part_done / (now - self.part_t0)
        if self.unit and part_rate > 0:
            where.append(f"{part_rate:.3g} {self.unit}/s")
        if self.part and part_rate > 0:
            name, size = self.part
            end = min((self.index + 1) * size, self.total)
            left.append(f"{name} ~{duration((end - completed) / part_rate)} left")
            if self.total > size:
                # the rate over the whole job so far: it holds the pauses between parts (an
                # epoch's evaluation) once there were some
                whole = rate if self.index > 0 and rate > 0 else part_rate
                left.append(f"run ~{duration((self.total - completed) / whole)} left")
        elif rate > 0:
            left.append(f"~{duration((self.total - completed) / rate)} left")
        return where, left


@contextmanager
def progress_bar(
    label: str,
    total: int,
    show: bool = True,
    *,
    fields: dict[str, str] | None = None,
    transient: bool = True,
    every_s: float | None = None,
    rate: str | None = None,
    part: tuple[str, int] | None = None,
) -> Iterator[Callable[..., None]]:
    """A rich progress bar on stderr; yields ``update(n, **fields)``.

    ``fields`` maps a name to its format spec, e.g. ``{"loss": ".4f"}``, shown next to the bar and
    set through ``update(n, loss=...)``. Off a terminal (a log, a pipe) there is no bar but a
    line per 10 % once the work has run for 5 s, so a log shows a long job is alive. Used by
    `run`, `eval`, `collect` and `train`.

    Optional, for long jobs: ``every_s`` adds, off a terminal, a line whenever that long passed
    since the last one (``$CTRLBOX_PROGRESS_EVERY_S`` overrides it); ``rate`` names the unit whose
    speed is shown (``"steps"``: ``6.1 steps/s``); ``part`` = (name, size) says which part the job
    is in and the time left of it and of the whole, e.g. ``("epoch", 3000)``. With any of them a
    line reads ``training: 12% (720/6000), epoch 1/2 at 720/3000, loss 0.0123, 6.1 steps/s,
    2 min 00 s, epoch ~6 min 20 s left, run ~15 min 40 s left``.
    """
    from rich import progress as rp

    fields = fields or {}
    paced = every_s is not None or rate is not None or part is not None
    if every_s is not None and os.environ.get(PROGRESS_EVERY_ENV):
        with suppress(ValueError):  # a wrong value leaves the caller's
            every_s = max(0.0, float(os.environ[PROGRESS_EVERY_ENV]))
    if show and not err_console.is_terminal:
        if paced:
            yield _paced_lines(label, total, fields, every_s, _Pace(total, rate, part))
        else:
            yield _progress_lines(label, total, fields)
        return
    columns = [rp.TextColumn(label), rp.BarColumn(), rp.MofNCompleteColumn()]
    columns += [rp.TextColumn(f"{k} {{task.fields[{k}]:{fmt}}}") for k, fmt in fields.items()]
    if paced:
        columns.append(rp.TextColumn("{task.fields[_pace]}"))
    columns += [rp.TimeElapsedColumn(), rp.TimeRemainingColumn()]
    progress = rp.Progress(
        *columns,
        console=err_console,
        transient=transient,
        disable=not show,
    )
    initial = {k: float("nan") for k in fields}
    if paced:
        initial["_pace"] = ""
    bar = progress.add_task(label, total=total, **initial)
    with progress:
        if not paced:
            yield lambda completed, **values: progress.update(bar, completed=completed, **values)
            return
        pace = _Pace(total, rate, part)

        def update(completed: int, **values: float) -> None:
            now = time.monotonic()
            pace.update(completed, now)
            where, left = pace.pieces(completed, now)
            # rich's own columns give the elapsed time and the run's time left
            text = ", ".join(where + [t for t in left if not t.startswith(("run ", "~"))])
            progress.update(bar, completed=completed, _pace=text, **values)

        yield update


def _paced_lines(
    label: str,
    total: int,
    fields: dict[str, str],
    every_s: float | None,
    pace: _Pace,
) -> Callable[..., None]:
    started = time.monotonic()
    quiet = PROGRESS_QUIET_S if every_s is None else min(PROGRESS_QUIET_S, every_s)
    printed = [0, started]  # the last percentage step printed, and when a line was printed

    def update(completed: int, **values: float) -> None:
        now = time.monotonic()
        if pace.n0 is None:  # the work begins: what came before (loading) is not its pace
            printed[1] = now
        pace.update(completed, now)
        elapsed = now - started
        percent = 100 * completed // max(total, 1)
        step = percent - percent % PROGRESS_STEP_PERCENT
        due = step > printed[0] or (every_s is not None and now - printed[1] >= every_s)
        if elapsed < quiet or not due:
            return
        where, left = pace.pieces(completed, now)
        if not left:  # no rate measured yet
            return
        printed[0], printed[1] = max(printed[0], step), now
        extra = [f"{k} {values[k]:{fmt}}" for k, fmt in fields.items() if k in values]
        parts = [f"{label}: {percent}% ({completed}/{total})", *where, *extra]
        parts += [duration(elapsed), *left]
        err_console.print(", ".join(parts), highlight=False)

    return update


def _progress_lines(label: str, total: int, fields: dict[str, str]) -> Callable[..., None]:
    started = time.monotonic()
    printed = [0]  # the last percentage printed

    def update(completed: int, **values: float) -> None:
        elapsed = time.monotonic() - started
        percent = 100 * completed // max(total, 1)
        step = percent - percent % PROGRESS_STEP_PERCENT
        if elapsed < PROGRESS_QUIET_S or step <= printed[0]:
            return
        printed[0] = step
        extra = "".join(f", {k} {values[k]:{fmt}}" for k, fmt in fields.items() if k in values)
        left = elapsed * (total - completed) / max(completed, 1)
        err_console.print(
            f"{label}: {step}% ({completed}/{total}){extra}, {elapsed:.0f} s, ~{left:.0f} s left",
            highlight=False,
        )

    return update


def print_summary(s: dict, console: Console) -> None:
    from rich.table import Table

    table = Table(title=f"{s['controller']} on {s['target']}, task {s['task']}")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    n = s["episodes"]
    table.add_row("episodes", str(n))
    table.add_row("return (mean ± std)", f"{s['return_mean']:.3f} ± {s['return_std']:.3f}")
    if n:
        table.add_row("return (min / max)", f"{min(s['returns']):.3f} / {max(s['returns']):.3f}")
    table.add_row("steps (mean)", f"{sum(s['steps']) / max(n, 1):.0f}")
    table.add_row("terminated", f"{sum(s['terminated'])} of {n}")
    switches = [len(sw) for sw in s["switch_steps"]]
    table.add_row(
        "handover switches", f"{sum(switches)} (episodes with any: {sum(map(bool, switches))})"
    )
    lat = s["latency_us"]
    batch = s.get("batch_size") or 1
    per = f" (a step of all {batch})" if batch > 1 else ""
    table.add_row(
        f"latency p50 / p99 / max{per}",
        f"{lat['p50']:.1f} / {lat['p99']:.1f} / {lat['max']:.0f} µs",
    )
    # Unpaced, a miss is a step whose computation took longer than the control period.
    paced = s.get("jitter_us") is not None
    table.add_row(
        "deadline misses" + ("" if paced else " (compute > period)"), str(s["deadline_misses"])
    )
    if paced and s.get("compute_over_period") is not None:
        table.add_row("steps with compute > period", f"{s['compute_over_period']:.2%}")
    if s.get("jitter_us"):
        jit = s["jitter_us"]
        table.add_row(
            "period jitter p50 / p99 / max",
            f"{jit['p50']:.0f} / {jit['p99']:.0f} / {jit['max']:.0f} µs",
        )
    stats = s.get("target_stats") or {}
    if stats:
        table.add_row(
            "link: received / sent / CRC errors",
            f"{stats.get('received', 0)} / {stats.get('sent', 0)} / {stats.get('crc_errors', 0)}",
        )
        table.add_row(
            "states missed / late",
            f"{stats.get('missed_states', 0)} / {stats.get('late_states', 0)}",
        )
        if stats.get("behind_states"):
            table.add_row("states the device sent behind real time", str(stats["behind_states"]))
        if "rtt_us" in stats:
            rtt = stats["rtt_us"]
            table.add_row("round trip p50 / p99", f"{rtt['p50']:.0f} / {rtt['p99']:.0f} µs")
    for key, value in (s.get("controller_stats") or {}).items():
        label = key.replace("_us", "").replace("_", " ")
        if isinstance(value, dict):  # a timing: {p50, p99, max} in µs
            table.add_row(
                f"{label} p50 / p99 / max",
                f"{value['p50']:.0f} / {value['p99']:.0f} / {value['max']:.0f} µs",
            )
        else:
            table.add_row(label, str(value))
    if s.get("stop_reason"):
        table.add_row("stopped", s["stop_reason"])
    console.print(table)
