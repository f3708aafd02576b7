"""``ctrlbox report``: the reproduction report from the result files (a plugin command)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from ctrlbox.console import err_console, fail


def report(
    experiment: Annotated[
        Path, typer.Option(help="Experiment file whose cells the report lays out.")
    ] = Path("experiments/paper.toml"),
    results: Annotated[Path, typer.Option(help="Folder of the grid's result files.")] = Path(
        "analysis/results"
    ),
    budget: Annotated[str, typer.Option(help="Budget of the cells to report.")] = "cpu",
    out: Annotated[Path, typer.Option(help="Folder to write REPORT.md and figures/ into.")] = Path(
        "report"
    ),
    strict: Annotated[
        bool,
        typer.Option(help="Refuse (exit 1, nothing written) if any input file is damaged."),
    ] = False,
) -> None:
    """Write OUT/REPORT.md and its figures from the result files alone (seconds, no training).

    Cells without a result file are marked missing. A damaged file (unreadable, or not of its
    schema) is left out with a warning naming it, and listed in the report; --strict refuses
    instead. Example: ctrlbox report --out report
    """
    from ctrlbox.analysis.experiment import ExperimentError, load_experiment
    from ctrlbox.analysis.report.build import build_report, read_inputs

    started = time.perf_counter()
    try:
        exp = load_experiment(experiment)
        exp.budget(budget)
    except ExperimentError as exc:
        fail(str(exc))
    if not results.is_dir():
        fail(f"no results folder {results}: run `ctrlbox grid run {experiment}` first")
    inputs = read_inputs(exp, results, budget)
    for path, reason in sorted(inputs.damaged.items()):
        err_console.print(
            f"[yellow]warning:[/] damaged {path}: {reason}; left out of the report",
            soft_wrap=True,
            highlight=False,
        )
    if strict and inputs.damaged:
        fail(
            f"{len(inputs.damaged)} damaged input files (listed above); --strict: nothing "
            f"written to {out}. Restore them (e.g. git checkout -- FILE) or delete them and "
            "make them again",
            code=1,
        )
    try:
        path = build_report(inputs, out)
    except OSError as exc:
        fail(f"cannot write the report into {out}: {exc.strerror}")
    figures = sorted((out / "figures").glob("*.png"))
    damaged = f", {len(inputs.damaged)} damaged files left out" if inputs.damaged else ""
    err_console.print(
        f"wrote {path} ({len(inputs.results)} of {len(exp.cells)} cells, {len(figures)} "
        f"figures{damaged}) in {time.perf_counter() - started:.1f} s"
    )
