"""Experiment files: budgets, datasets and cells of a study, read from TOML and checked.

An experiment file (``experiments/paper.toml`` is the paper's) has three kinds of tables::

    [budgets.cpu]                  # what a cell trains for
    epochs = 2
    steps_per_epoch = 3000
    warmup_steps = 1000
    eval_episodes = 30

    [datasets.stabilize-expert]    # how a dataset is made (``ctrlbox collect``'s options)
    id = "ctrlbox/stabilize/grid-lqr-v0"
    task = "stabilize"
    behavior = "lqr"
    episodes = 500
    options = { action_noise = 0.0 }

    [[grid]]                       # cells: the product of the lists
    table = "expert"
    dataset = "stabilize-expert"
    models = ["dt", "dlstm", "bc"]
    compat = ["paper", "release"]
    seeds = [0, 1, 2]

A cell is one (dataset, model, model options, compat, seed): one training and one evaluation at a
budget. Everything is checked before anything runs: unknown keys, tasks, models, budgets or
datasets, and two grid entries that make the same cell are refused with the file's line and the
reason (:class:`ExperimentError`).
"""

from __future__ import annotations

import itertools
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import ctrlbox.values as values
from ctrlbox.learned.choices import COMPATS, KINDS, QUALITIES, default_quality
from ctrlbox.learned.train import TrainConfig
from ctrlbox.tomlfile import read_toml

MODELS = KINDS  # the models a grid entry may name (TrainConfig's choices)
BUDGET_KEYS = {
    "epochs": int,
    "steps_per_epoch": int,
    "warmup_steps": int,
    "eval_episodes": int,
    "description": str,
}
DATASET_KEYS = {"id", "task", "behavior", "quality", "episodes", "options", "description"}
GRID_KEYS = {
    "table",
    "dataset",
    "models",
    "compat",
    "seeds",
    "model_options",
    "batch_size",
    "note",
}
# ``ctrlbox collect`` options a dataset may set (the rest of its flags are fixed by the grid).
COLLECT_OPTIONS = {
    "action_noise",
    "action_labels",
    "seed",
    "ppo_timesteps",
    "ppo_envs",
    "ppo_option",
    "ppo_policy",
    "batch_size",
}


class ExperimentError(ValueError):
    """An experiment file that cannot run: the message names the line and the reason."""


@dataclass(frozen=True)
class Budget:
    name: str
    epochs: int
    steps_per_epoch: int
    warmup_steps: int
    eval_episodes: int
    description: str = ""

    @property
    def steps(self) -> int:
        return self.epochs * self.steps_per_epoch

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "epochs": self.epochs,
            "steps_per_epoch": self.steps_per_epoch,
            "warmup_steps": self.warmup_steps,
            "eval_episodes": self.eval_episodes,
        }


@dataclass(frozen=True)
class DatasetSpec:
    key: str
    id: str
    task: str
    behavior: str
    quality: str = "expert"
    episodes: int | None = None
    options: dict[str, Any] = field(default_factory=dict)
    description: str = ""

    @property
    def name(self) -> str:
        """The ``--name`` of ``ctrlbox collect`` that gives this id (ctrlbox/TASK/NAME-v0)."""
        return self.id.split("/")[-1].rsplit("-v", 1)[0]

    def depends_on(self) -> str | None:
        """The dataset whose PPO policy this one replays (``options.ppo_policy``), if any."""
        return self.options.get("ppo_policy")


@dataclass(frozen=True)
class Cell:
    table: str
    dataset: str  # key of a DatasetSpec
    task: str
    model: str
    compat: str
    seed: int
    model_options: tuple[tuple[str, Any], ...] = ()
    batch_size: int = 0  # 0: the paper's (64, BC 128)

    @property
    def id(self) -> str:
        """A file-safe name: dataset.model[-options][-batch_size=N].compat.sSEED."""
        opts = "".join(f"-{k}={v}" for k, v in self.model_options)
        if self.batch_size:
            opts += f"-batch_size={self.batch_size}"
        return f"{self.dataset}.{self.model}{opts}.{self.compat}.s{self.seed}"

    def as_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "table": self.table,
            "dataset": self.dataset,
            "task": self.task,
            "model": self.model,
            "compat": self.compat,
            "seed": self.seed,
            "model_options": dict(self.model_options),
            "batch_size": self.batch_size,
        }


@dataclass(frozen=True)
class Experiment:
    path: Path
    budgets: dict[str, Budget]
    datasets: dict[str, DatasetSpec]
    cells: list[Cell]
    rig: list[dict[str, Any]] = field(default_factory=list)  # rows of the real-system table

    def budget(self, name: str) -> Budget:
        if name not in self.budgets:
            raise ExperimentError(
                f"{self.path}: no budget {name!r}; budgets: {', '.join(self.budgets)}"
            )
        return self.budgets[name]

    def select(self, pattern: str | list[str] | tuple[str, ...] | None) -> list[Cell]:
        """The cells of table ``pattern``, or else those whose id matches it (a shell-style
        glob, or a substring); all for None. Several patterns (``--only`` repeated) select the
        cells that match any of them, in the file's order."""
        patterns = [pattern] if isinstance(pattern, str) else [p for p in pattern or () if p]
        if not patterns:
            return list(self.cells)
        chosen: set[str] = set()
        for one in patterns:
            chosen.update(c.id for c in self._select_one(one))
        return [c for c in self.cells if c.id in chosen]

    def _select_one(self, pattern: str) -> list[Cell]:
        if any(c.table == pattern for c in self.cells):
            return [c for c in self.cells if c.table == pattern]
        from fnmatch import fnmatch

        globbed = pattern if any(c in pattern for c in "*?[") else f"*{pattern}*"
        return [c for c in self.cells if fnmatch(c.id, globbed)]


# ---------------------------------------------------------------------- reading


def _line_of(lines: list[str], header: str, nth: int = 0, key: str | None = None) -> int:
    """1-based line of the ``nth`` table ``header`` (or of ``key =`` inside it); 0 if not found."""
    seen = -1
    for i, line in enumerate(lines):
        if line.strip().startswith(header):
            seen += 1
            if seen == nth:
                if key is None:
                    return i + 1
                for j in range(i + 1, len(lines)):
                    if lines[j].lstrip().startswith("["):
                        break
                    if re.match(rf"\s*{re.escape(key)}\s*=", lines[j]):
                        return j + 1
                return i + 1
    return 0


def load_experiment(path: str | Path, known_tasks: list[str] | None = None) -> Experiment:
    """Read and check an experiment file; :class:`ExperimentError` names the line and the reason.

    ``known_tasks`` defaults to ctrlbox's task registry.
    """
    path = Path(path)
    raw, lines = read_toml(path, "experiment file", ExperimentError)
    if known_tasks is None:
        from ctrlbox.tasks import TASKS

        known_tasks = list(TASKS)

    def err(line: int, reason: str) -> ExperimentError:
        return ExperimentError(f"{path}:{line}: {reason}" if line else f"{path}: {reason}")

    tables = {"budgets", "datasets", "grid", "rig", "title", "description"}
    unknown_top = sorted(set(raw) - tables)
    if unknown_top:
        key = unknown_top[0]
        raise err(
            _line_of(lines, f"[{key}") or _line_of(lines, key),
            f"unknown table {key!r}; an experiment file has budgets, datasets, grid and rig",
        )

    budgets: dict[str, Budget] = {}
    for name, table in raw.get("budgets", {}).items():
        header = f"[budgets.{name}]"
        for key, value in table.items():
            if key not in BUDGET_KEYS:
                raise err(
                    _line_of(lines, header, key=key),
                    f"unknown budget key {key!r}; budget keys: {', '.join(BUDGET_KEYS)}",
                )
            kind = BUDGET_KEYS[key]
            if not isinstance(value, kind) or isinstance(value, bool):
                bad = f"must be {'an integer' if kind is int else 'a string'}, got {value!r}"
            else:  # the range of the TrainConfig field the budget sets
                bad = values.rule_of(TrainConfig, key).problem(value) if kind is int else None
            if bad:
                raise err(_line_of(lines, header, key=key), f"budget {name}: {key} {bad}")
        missing = sorted(set(BUDGET_KEYS) - {"description"} - set(table))
        if missing:
            raise err(_line_of(lines, header), f"budget {name} lacks {', '.join(missing)}")
        budgets[name] = Budget(name=name, **table)

    datasets: dict[str, DatasetSpec] = {}
    for key, table in raw.get("datasets", {}).items():
        header = f"[datasets.{key}]"
        for k in table:
            if k not in DATASET_KEYS:
                raise err(
                    _line_of(lines, header, key=k),
                    f"unknown dataset key {k!r}; dataset keys: {', '.join(sorted(DATASET_KEYS))}",
                )
        for k in ("id", "task", "behavior"):
            if k not in table:
                raise err(_line_of(lines, header), f"dataset {key} lacks {k}")
        if table["task"] not in known_tasks:
            raise err(
                _line_of(lines, header, key="task"),
                f"unknown task {table['task']!r}; valid tasks: {', '.join(known_tasks)}",
            )
        expected = f"ctrlbox/{table['task']}/"
        if not str(table["id"]).startswith(expected) or not re.search(r"-v\d+$", table["id"]):
            raise err(
                _line_of(lines, header, key="id"),
                f"dataset {key}: id must look like {expected}NAME-v0, got {table['id']!r}",
            )
        options = dict(table.get("options", {}))
        for k in options:
            if k not in COLLECT_OPTIONS:
                raise err(
                    _line_of(lines, header, key="options"),
                    f"dataset {key}: unknown collect option {k!r}; "
                    f"options: {', '.join(sorted(COLLECT_OPTIONS))}",
                )
        quality = table.get("quality", default_quality(str(table.get("behavior"))))
        if quality not in QUALITIES:
            raise err(
                _line_of(lines, header, key="quality"), f"quality must be {' or '.join(QUALITIES)}"
            )
        datasets[key] = DatasetSpec(
            key=key,
            id=table["id"],
            task=table["task"],
            behavior=table["behavior"],
            quality=quality,
            episodes=table.get("episodes"),
            options=options,
            description=table.get("description", ""),
        )
    for spec in datasets.values():
        dep = spec.depends_on()
        if dep is not None and dep not in datasets:
            raise err(
                _line_of(lines, f"[datasets.{spec.key}]", key="options"),
                f"dataset {spec.key}: ppo_policy {dep!r} is not a dataset of this file",
            )

    cells: list[Cell] = []
    where: dict[str, int] = {}
    for n, entry in enumerate(raw.get("grid", [])):
        line = _line_of(lines, "[[grid]]", nth=n)
        for k in entry:
            if k not in GRID_KEYS:
                raise err(
                    _line_of(lines, "[[grid]]", nth=n, key=k),
                    f"unknown grid key {k!r}; grid keys: {', '.join(sorted(GRID_KEYS))}",
                )
        if entry.get("dataset") not in datasets:
            raise err(
                _line_of(lines, "[[grid]]", nth=n, key="dataset") or line,
                f"unknown dataset {entry.get('dataset')!r}; datasets: {', '.join(datasets)}",
            )
        models = entry.get("models", list(MODELS))
        compats = entry.get("compat", ["paper"])
        seeds = entry.get("seeds", [0])
        for value, valid, what in ((models, MODELS, "model"), (compats, COMPATS, "compat")):
            bad = [v for v in value if v not in valid]
            if bad:
                raise err(
                    _line_of(lines, "[[grid]]", nth=n, key=f"{what}s")
                    or _line_of(lines, "[[grid]]", nth=n, key=what),
                    f"unknown {what} {bad[0]!r}; valid: {', '.join(valid)}",
                )
        seed_rule = values.rule_of(TrainConfig, "seed")
        if not all(isinstance(s, int) and not seed_rule.problem(s) for s in seeds):
            raise err(
                _line_of(lines, "[[grid]]", nth=n, key="seeds"),
                f"seeds must be integers {seed_rule.describe()}",
            )
        options = tuple(sorted(entry.get("model_options", {}).items()))
        batch_size = entry.get("batch_size", 0)
        batch_rule = values.rule_of(TrainConfig, "batch_size")
        wrong = isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1
        if "batch_size" in entry and (wrong or batch_rule.problem(batch_size)):
            raise err(
                _line_of(lines, "[[grid]]", nth=n, key="batch_size"),
                f"batch_size must be an integer in [1, {batch_rule.high:g}], got {batch_size!r}",
            )
        spec = datasets[entry["dataset"]]
        for model, compat, seed in itertools.product(models, compats, seeds):
            cell = Cell(
                table=entry.get("table", "other"),
                dataset=spec.key,
                task=spec.task,
                model=model,
                compat=compat,
                seed=seed,
                model_options=options,
                batch_size=batch_size,
            )
            if cell.id in where:
                raise err(
                    line,
                    f"cell {cell.id} is made twice (also by the grid at line {where[cell.id]})",
                )
            where[cell.id] = line
            cells.append(cell)

    rig = parse_rig_rows(
        raw.get("rig", []),
        {c.id: c for c in cells},
        lambda n, key=None: _line_of(lines, "[[rig]]", nth=n, key=key),
        err,
    )
    return Experiment(path=path, budgets=budgets, datasets=datasets, cells=cells, rig=rig)


# The [[rig]] rows: the paper's real-system table, run by `ctrlbox grid rig`.
RIG_KEYS = {"row", "cell", "seeds", "args", "initial", "paper", "note"}


def parse_rig_rows(entries: list[dict], cells_by_id: dict, line_of, err) -> list[dict[str, Any]]:
    """The experiment file's ``[[rig]]`` tables, checked: each names a cell the grid makes and
    the seeds of that cell to run. ``line_of(n, key)`` is the line of the n-th table (or of its
    key), ``err(line, reason)`` the error to raise. A parsed row's ``cells`` maps each seed to
    its cell id; :func:`row_seeds` reads the seeds from it."""
    rows = []
    for n, entry in enumerate(entries):
        line = line_of(n)
        for k in entry:
            if k not in RIG_KEYS:
                raise err(
                    line_of(n, k),
                    f"unknown rig key {k!r}; rig keys: {', '.join(sorted(RIG_KEYS))}",
                )
        if "row" not in entry or entry.get("cell") not in cells_by_id:
            raise err(line, f"a rig row needs a row name and the id of a cell, got {entry!r}")
        if entry.get("initial", "hanging") not in ("hanging", "upright"):
            raise err(line, "initial must be hanging or upright")
        cell = cells_by_id[entry["cell"]]
        seeds = entry.get("seeds", [cell.seed])
        if (
            not isinstance(seeds, list)
            or not seeds
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds)
        ):
            raise err(line, f"seeds must be a list of seeds (integers >= 0), got {seeds!r}")
        cells_of = {s: re.sub(r"\.s\d+$", f".s{s}", cell.id) for s in sorted(set(seeds))}
        unknown = [c for c in cells_of.values() if c not in cells_by_id]
        if unknown:
            missing = ", ".join(unknown)
            raise err(line, f"seeds {seeds} name cells the grid does not make: {missing}")
        rows.append(
            {
                **{k: v for k, v in entry.items() if k != "seeds"},
                "order": n,
                "controller": cell.model,
                "task": cell.task,
                "cells": cells_of,
                "args": [str(a) for a in entry.get("args", [])],
            }
        )
    return rows


def row_seeds(row: dict[str, Any]) -> list[int]:
    """The seeds of a parsed rig row's cell, in order."""
    return sorted(row["cells"])
