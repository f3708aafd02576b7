"""What the report is built from: the experiment file, the grid's result files (fp32 and bf16),
the datasets' statistics, the probe, latency and rig files, and the paper's values.

A cell trained in both precisions is reported in the default training precision
(:data:`ctrlbox.learned.train.DEFAULT_PRECISION`); a cell trained only in the other one is
reported in that one, marked (see :meth:`Group.per_seed`). Both sets stay available for the
bf16-against-fp32 table.

Every file is checked against its schema (:mod:`~ctrlbox.analysis.result_files`) before use. A
damaged one is left out, as if it were not there, and entered in :attr:`Inputs.damaged` (path ->
what is wrong): the report lists those files and ``ctrlbox report`` warns about each.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ctrlbox.analysis.experiment import Experiment
from ctrlbox.analysis.result_files import (
    DamagedFileError,
    load_dataset_stats,
    load_latency,
    load_probe,
    load_rig,
)
from ctrlbox.analysis.results_table import PAPER_VALUES, load_paper_values, load_results

LATENCY_FILE = "latency.json"


@dataclass
class Inputs:
    experiment: Experiment
    budget: str
    results_dir: Path
    results: dict[str, dict[str, Any]]
    paper: dict[str, Any]
    datasets: dict[str, dict[str, Any]]
    probes: dict[str, dict[str, Any]]
    latency: list[dict[str, Any]]
    latency_meta: dict[str, Any]
    fp32: dict[str, dict[str, Any]]  # the cells trained in fp32 (results folder BUDGET)
    bf16: dict[str, dict[str, Any]]  # the cells trained in bf16 (results folder BUDGET-bf16)
    rig: list[dict[str, Any]]
    damaged: dict[Path, str] = field(default_factory=dict)  # file -> what is wrong with it
    # budget name -> cell id -> result, for the experiment's budgets of more steps than this one
    # (the default precision where a cell has both): what the answer's budget question reads
    other_budgets: dict[str, dict[str, dict[str, Any]]] = field(default_factory=dict)


def _read_json_folder(
    folder: Path, load: Callable[[Path], dict[str, Any] | None], damaged: dict[Path, str]
) -> dict[str, dict[str, Any]]:
    """name -> content of the folder's ``*.json`` files that ``load`` accepts; the others go to
    ``damaged``."""
    out = {}
    for path in sorted(folder.glob("*.json")):
        try:
            data = load(path)
        except DamagedFileError as exc:
            damaged[exc.path] = exc.reason
            continue
        if data is not None:
            out[path.stem] = data
    return out


def read_inputs(
    experiment: Experiment, results_dir: Path, budget: str, paper_values: Path = PAPER_VALUES
) -> Inputs:
    from ctrlbox.analysis.result_files import run_folder
    from ctrlbox.learned.train import DEFAULT_PRECISION

    damaged: dict[Path, str] = {}
    latency_meta: dict[str, Any] = {}
    try:
        latency_meta = dict(load_latency(results_dir / LATENCY_FILE) or {})
    except DamagedFileError as exc:
        damaged[exc.path] = exc.reason
    latency = latency_meta.pop("rows", [])
    by_precision = {
        p: load_results(experiment, results_dir, budget, p, damaged) for p in ("fp32", "bf16")
    }
    chosen = experiment.budget(budget)
    probes = {
        p: _read_json_folder(results_dir / run_folder(chosen, p) / "probes", load_probe, damaged)
        for p in by_precision
    }
    datasets = _read_json_folder(results_dir / "datasets", load_dataset_stats, damaged)
    rig = list(_read_json_folder(results_dir / "rig", load_rig, damaged).values())
    other = "bf16" if DEFAULT_PRECISION == "fp32" else "fp32"
    other_budgets = {}
    for name, b in experiment.budgets.items():
        if b.steps <= chosen.steps:
            continue
        found = {
            p: load_results(experiment, results_dir, name, p, damaged)
            for p in (other, DEFAULT_PRECISION)
        }
        if any(found.values()):
            other_budgets[name] = {**found[other], **found[DEFAULT_PRECISION]}
    return Inputs(
        experiment=experiment,
        budget=budget,
        results_dir=results_dir,
        results={**by_precision[other], **by_precision[DEFAULT_PRECISION]},
        paper=load_paper_values(paper_values, damaged),
        datasets=datasets,
        probes={**probes[other], **probes[DEFAULT_PRECISION]},
        latency=latency,
        latency_meta=latency_meta,
        fp32=by_precision["fp32"],
        bf16=by_precision["bf16"],
        rig=rig,
        damaged=damaged,
        other_budgets=other_budgets,
    )
