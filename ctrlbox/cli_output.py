"""What the command line shares and prints: errors, KEY=VALUE options, the progress bar, the
run summary table. Plugin commands (``ctrlbox.hw``, ``ctrlbox.learned``) use these too."""

from __future__ import annotations

import math
import os
import signal
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from enum import StrEnum
from typing import NoReturn

import typer
from rich.console import Console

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
) -> None:
    """Fail (exit 2) unless ``value`` is None or a finite number in ``[low, high]`` (``(low,
    high]`` with ``low_open``): typer's ranges let NaN and infinity through."""
    if value is None:
        return
    if not math.isfinite(value):
        fail(f"{flag} must be a finite number, got {value}")
    if high is None:
        rule, bad = (
            f"{'>' if low_open else '>='} {low:g}",
            low is not None and (value <= low if low_open else value < low),
        )
    else:
        lo = "-inf" if low is None else f"{low:g}"
        rule = f"in {'(' if low_open else '['}{lo}, {high:g}]"
        bad = value > high or (low is not None and (value <= low if low_open else value < low))
    if bad:
        fail(f"{flag} must be {rule}, got {value:g}")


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


@contextmanager
def progress_bar(
    label: str,
    total: int,
    show: bool = True,
    *,
    fields: dict[str, str] | None = None,
    transient: bool = True,
) -> Iterator[Callable[..., None]]:
    """A rich progress bar on stderr; yields ``update(n, **fields)``.

    ``fields`` maps a name to its format spec, e.g. ``{"loss": ".4f"}``, shown next to the bar and
    set through ``update(n, loss=...)``. Off a terminal (a log, a pipe) there is no bar but a
    line per 10 % once the work has run for 5 s, so a log shows a long job is alive. Used by
    `run`, `eval`, `collect` and `train`.
    """
    from rich import progress as rp

    fields = fields or {}
    if show and not err_console.is_terminal:
        yield _progress_lines(label, total, fields)
        return
    columns = [rp.TextColumn(label), rp.BarColumn(), rp.MofNCompleteColumn()]
    columns += [rp.TextColumn(f"{k} {{task.fields[{k}]:{fmt}}}") for k, fmt in fields.items()]
    columns += [rp.TimeElapsedColumn(), rp.TimeRemainingColumn()]
    progress = rp.Progress(
        *columns,
        console=err_console,
        transient=transient,
        disable=not show,
    )
    bar = progress.add_task(label, total=total, **{k: float("nan") for k in fields})
    with progress:
        yield lambda completed, **values: progress.update(bar, completed=completed, **values)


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
    if s.get("stop_reason"):
        table.add_row("stopped", s["stop_reason"])
    console.print(table)
