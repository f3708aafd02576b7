"""Result files into numbers: the cells of an experiment with their results, grouped over seeds.

Everything here reads what the grid wrote (``RESULTS/BUDGET/CELL.json``) and the experiment file
that says which cells exist; a cell without a result file is *missing*, never estimated.
Confidence intervals are over seeds (Student's t, 95 %), not over evaluation episodes.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ctrlbox.analysis.experiment import Cell, Experiment
from ctrlbox.analysis.result_files import DamagedFileError, load_result, result_path

MISSING = "missing"
BF16_MARK = " ᵇ"  # after a per-seed number: the cell was trained in bf16
DIRTY_MARK = " ᵈ"  # after a per-seed number: trained from uncommitted code (see is_dirty)


def is_dirty(result: dict[str, Any]) -> bool:
    """Whether a result was made from code with uncommitted changes: its ``code.git_commit`` ends
    in ``+dirty``, or it records ``allow_dirty: true`` (at the top or under ``code``)."""
    code = result.get("code", {})
    return (
        str(code.get("git_commit", "")).endswith("+dirty")
        or result.get("allow_dirty") is True
        or code.get("allow_dirty") is True
    )


MODEL_NAMES = {"dt": "DT", "dlstm": "DLSTM", "bc": "BC"}
TASK_NAMES = {
    "pendulum": "Pendulum-v1 (swing-up)",
    "inverted-pendulum": "InvertedPendulum-v5 (stabilization)",
    "swingup": "Furuta swing-up",
    "stabilize": "Furuta stabilization",
}
# What the paper reports (its tables, datasets and claims, in the project's words), beside this
# module in analysis/: the report's paper columns and claims table.
PAPER_VALUES = Path(__file__).with_name("paper_values.toml")

# the paper_values.toml key of each ctrlbox task
PAPER_ENV = {
    "pendulum": "pendulum",
    "inverted-pendulum": "inverted-pendulum",
    "swingup": "furuta-swingup",
    "stabilize": "furuta-stabilize",
}


@dataclass
class Group:
    """The cells that differ only in their seed, with the results that exist."""

    key: tuple
    cells: list[Cell]
    results: dict[int, dict[str, Any]] = field(default_factory=dict)  # seed -> result

    @property
    def seeds(self) -> list[int]:
        return sorted(c.seed for c in self.cells)

    @property
    def means(self) -> list[float]:
        return [self.results[s]["mean"] for s in sorted(self.results)]

    @property
    def complete(self) -> bool:
        return len(self.results) == len(self.cells)

    def per_seed(self, seed: int) -> str:
        """mean ± std over the evaluation episodes; ``DIRTY_MARK`` after a cell trained from
        uncommitted code, ``BF16_MARK`` after a cell trained in bf16."""
        r = self.results.get(seed)
        if r is None:
            return MISSING
        mark = DIRTY_MARK if is_dirty(r) else ""
        mark += BF16_MARK if r.get("precision") == "bf16" else ""
        return f"{r['mean']:.3f} ± {r['std']:.3f}{mark}"

    def over_seeds(self) -> str:
        """mean [95 % CI] over the seeds that have results; says how many of how many."""
        m = self.means
        if not m:
            return MISSING
        mean, lo, hi = mean_ci(m)
        text = f"{mean:.3f}" if len(m) == 1 else f"{mean:.3f} [{lo:.3f}, {hi:.3f}]"
        if not self.complete:
            text += f" ({len(m)} of {len(self.cells)} seeds)"
        if any(is_dirty(r) for r in self.results.values()):
            text += DIRTY_MARK  # some of its seeds were trained from uncommitted code
        if any(r.get("precision") == "bf16" for r in self.results.values()):
            text += BF16_MARK  # some of its seeds were trained in bf16
        return text

    def cpu_minutes(self) -> str:
        cpu = [r.get("train_cpu_seconds", 0.0) for r in self.results.values()]
        return f"{np.mean(cpu) / 60:.0f}" if cpu else ""

    def final_losses(self) -> list[float]:
        return [r["learning_curve"][-1]["loss"] for r in self.results.values()]


def mean_ci(values: list[float], level: float = 0.95) -> tuple[float, float, float]:
    """Mean and the ``level`` confidence interval of the mean (Student's t); the interval is the
    mean itself for one value."""
    from scipy import stats

    x = np.asarray(values, dtype=float)
    mean = float(x.mean())
    if len(x) < 2:
        return mean, mean, mean
    half = float(stats.t.ppf(0.5 + level / 2, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x)))
    return mean, mean - half, mean + half


def load_results(
    experiment: Experiment,
    results: Path,
    budget_name: str,
    precision: str = "fp32",
    damaged: dict[Path, str] | None = None,
) -> dict[str, dict[str, Any]]:
    """cell id -> result, for the experiment's cells that have a result file of its schema; a
    damaged one (:class:`~ctrlbox.analysis.result_files.DamagedFileError`) is left out, and entered
    in ``damaged`` (path -> what is wrong) where given."""
    budget = experiment.budget(budget_name)
    out = {}
    for cell in experiment.cells:
        path = result_path(results, budget, cell, precision)
        try:
            res = load_result(path)
        except DamagedFileError as exc:
            if damaged is not None:
                damaged[exc.path] = exc.reason
            continue
        if res is not None:
            out[cell.id] = res
    return out


def group_cells(cells: list[Cell], results: dict[str, dict[str, Any]]) -> dict[tuple, Group]:
    """Cells grouped by everything but the seed, in the order they come."""
    groups: dict[tuple, Group] = {}
    for cell in cells:
        options = cell.model_options + (
            (("batch_size", cell.batch_size),) if cell.batch_size else ()
        )
        key = (cell.dataset, cell.model, options, cell.compat)
        group = groups.setdefault(key, Group(key, []))
        group.cells.append(cell)
        if cell.id in results:
            group.results[cell.seed] = results[cell.id]
    return groups


def load_paper_values(path: Path, damaged: dict[Path, str] | None = None) -> dict[str, Any]:
    """The paper's reported values (``analysis/paper_values.toml``); empty where there is none,
    and where the file is damaged (then entered in ``damaged``, path -> what is wrong)."""
    from ctrlbox.analysis.result_files import read_bytes

    try:
        data = read_bytes(path)
        return {} if data is None else tomllib.loads(data.decode("utf-8"))
    except (DamagedFileError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        if damaged is not None:
            reason = (
                exc.reason if isinstance(exc, DamagedFileError) else f"is not valid TOML: {exc}"
            )
            damaged[path] = reason
        return {}


def paper_entry(values: dict[str, Any], table: str, task: str, model: str) -> dict | None:
    """The paper's entry for (table, environment, model); None if it reports none."""
    env = PAPER_ENV.get(task, task)
    return next(
        (e for e in values.get(table, []) if e.get("env") == env and e.get("model") == model),
        None,
    )


def paper_dataset(
    values: dict[str, Any], task: str, quality: str, options: dict[str, Any]
) -> dict | None:
    """The paper's dataset row (trajectories, TQ) that a dataset of ours stands for: same
    environment and kind (expert or replay), and no command noise or label choice of our own."""
    if options.get("action_noise") or options.get("action_labels", "applied") != "applied":
        return None
    env = PAPER_ENV.get(task, task)
    return next(
        (d for d in values.get("dataset", []) if d.get("env") == env and d.get("kind") == quality),
        None,
    )


def paper_value(values: dict[str, Any], table: str, task: str, model: str) -> str:
    """The paper's number for (table, environment, model), as it reports it; "—" if none."""
    entry = paper_entry(values, table, task, model)
    if entry is None:
        return "—"
    text = f"{entry['mean']:.2f}"
    if "std" in entry:
        text += f" ± {entry['std']:.2f}"
    return text + (" (?)" if entry.get("uncertain") else "")


def paper_number(values: dict[str, Any], table: str, task: str, model: str) -> float | None:
    """The paper's mean for (table, environment, model) as a number; None if it reports none."""
    entry = paper_entry(values, table, task, model)
    return None if entry is None else float(entry["mean"])


def action_noise(experiment: Experiment, dataset_key: str) -> float:
    return float(experiment.datasets[dataset_key].options.get("action_noise", 0.0))
