"""The options and loaders the ``ctrlbox grid`` commands share (analysis/grid/commands.py and
analysis/grid/finished.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ctrlbox.console import fail
from ctrlbox.learned.choices import PRECISIONS

FileArg = Annotated[Path, typer.Argument(help="Experiment file, e.g. experiments/paper.toml.")]
ResultsOpt = Annotated[
    Path, typer.Option(help="Folder of result files (one JSON a cell, committed).")
]
RunsOpt = Annotated[Path, typer.Option(help="Folder of the cells' checkpoints (not committed).")]
BudgetOpt = Annotated[str, typer.Option(help="Budget of the experiment file: quick, cpu, paper.")]
OnlyOpt = Annotated[
    list[str] | None,
    typer.Option(
        metavar="PATTERN",
        help="Only cells whose id or table matches (glob or substring), e.g. expert; repeat it "
        "for the cells that match any of them.",
    ),
]


def only_flags(only: list[str] | None) -> str:
    """``--only 'A' --only 'B'``: the flags that select what ``only`` selects, quoted for a
    shell (empty for None)."""
    import shlex

    return " ".join(f"--only {shlex.quote(p)}" for p in only or ())


def shown_only(only: list[str] | None) -> str:
    """The patterns of ``--only`` for a message: ``'A'``, or ``'A' or 'B'``."""
    return " or ".join(repr(p) for p in only or ()) or "(none)"


def _check_precision(value: str) -> str:
    if value not in PRECISIONS:
        fail(f"unknown precision {value!r}; valid: {', '.join(PRECISIONS)}")
    return value


PrecisionOpt = Annotated[
    str,
    typer.Option(
        help="fp32, or bf16 (autocast): which cells (results under BUDGET-bf16 for bf16).",
        callback=_check_precision,
    ),
]


def load_or_fail(path: Path):  # -> Experiment
    from ctrlbox.analysis.experiment import ExperimentError, load_experiment

    try:
        return load_experiment(path)
    except ExperimentError as exc:
        fail(str(exc))


def load_with_budget(path: Path, budget: str):  # -> (Experiment, Budget)
    from ctrlbox.analysis.experiment import ExperimentError

    experiment = load_or_fail(path)
    try:
        return experiment, experiment.budget(budget)
    except ExperimentError as exc:
        fail(str(exc))


def select_or_fail(experiment, only: list[str] | None, file: Path) -> list:  # -> list[Cell]
    """The cells ``--only`` selects; none is an error that names the tables there are."""
    cells = experiment.select(only)
    if not cells:
        tables = ", ".join(dict.fromkeys(c.table for c in experiment.cells)) or "none"
        fail(
            f"no cell matches --only {shown_only(only)}; tables: {tables}, or a glob over the "
            f"cell ids (ctrlbox grid status {file} lists them)"
        )
    return cells
