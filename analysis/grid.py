"""The experiment grid: datasets made once, cells trained, evaluated and written as result files.

A cell's result is one JSON file, ``RESULTS/BUDGET/CELL.json``, written atomically when the cell
is done: a killed grid leaves no half result. Its checkpoint folder, ``RUNS/BUDGET/CELL``, holds
the training state after every epoch, so a rerun resumes a half-trained cell at its last epoch;
a cell whose result exists is skipped (``force`` trains it again).

Engines (analysis/grid_engines.py): ``local`` runs the cells on a process pool of ``workers``
processes (spawned, one torch thread each); ``ray`` makes each cell a Ray task (``num_cpus=1``,
``num_gpus=1`` on CUDA), on a local Ray (``ray.init(num_cpus=workers)``) or on the cluster at
``ray_address``. A cell is the same function on both, and on the CPU a seed gives the same
weights, so the same result.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ctrlbox.analysis.experiment import Budget, Cell, DatasetSpec, Experiment
from ctrlbox.atomic import write_json

RESULT_FORMAT = "ctrlbox-grid-result"


def running_marker(checkpoint: Path) -> Path:
    """The file beside a cell's checkpoint folder that holds the pid of the process training it
    (the checkpoint folder itself takes only checkpoint files)."""
    return checkpoint.with_name(f".{checkpoint.name}.running")


@dataclass(frozen=True)
class CellJob:
    """Everything a worker needs to run one cell (plain data: it crosses process boundaries)."""

    cell: dict[str, Any]
    budget: dict[str, Any]
    dataset_id: str
    dataset_sha256: str
    result_path: str
    checkpoint: str
    device: str
    precision: str
    code: dict[str, str]


# ---------------------------------------------------------------------- paths and state


def run_folder(budget: Budget, precision: str = "fp32") -> str:
    """``BUDGET``, or ``BUDGET-PRECISION`` for a precision other than fp32: a cell trained in
    bf16 is another measurement than the same cell in fp32, and gets its own file."""
    return budget.name if precision == "fp32" else f"{budget.name}-{precision}"


def result_path(results: Path, budget: Budget, cell: Cell, precision: str = "fp32") -> Path:
    return results / run_folder(budget, precision) / f"{cell.id}.json"


def checkpoint_path(runs: Path, budget: Budget, cell: Cell, precision: str = "fp32") -> Path:
    return runs / run_folder(budget, precision) / cell.id


def read_result(path: Path) -> dict[str, Any] | None:
    """The result at ``path``, or None where there is none (or it is not a result file)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return data if data.get("format") == RESULT_FORMAT else None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def finished_cell(
    results: Path, runs: Path, budget: Budget, cell: Cell, precision: str
) -> tuple[dict[str, Any], Path] | tuple[None, None]:
    """The result and checkpoint folder of a finished cell trained in ``precision``, else in
    another precision; (None, None) when no precision has both."""
    from ctrlbox.learned.train import PRECISIONS

    for p in dict.fromkeys((precision, *PRECISIONS)):
        result = read_result(result_path(results, budget, cell, p))
        ckpt = checkpoint_path(runs, budget, cell, p)
        if result is not None and (ckpt / "config.json").is_file():
            return result, ckpt
    return None, None


def cell_state(
    results: Path, runs: Path, budget: Budget, cell: Cell, precision: str = "fp32"
) -> dict[str, Any]:
    """done / running / partial (epochs saved, nobody training) / missing, with what is known."""
    result = read_result(result_path(results, budget, cell, precision))
    if result is not None:
        return {"state": "done", "result": result}
    ckpt = checkpoint_path(runs, budget, cell, precision)
    epochs = 0
    with contextlib.suppress(OSError, json.JSONDecodeError):
        epochs = len(json.loads((ckpt / "learning_curve.json").read_text()))
    try:
        pid = int(running_marker(ckpt).read_text())
    except (OSError, ValueError):
        pid = 0
    if pid and _pid_alive(pid):
        return {"state": "running", "epochs": epochs, "pid": pid}
    return {"state": "partial" if epochs else "missing", "epochs": epochs}


# ---------------------------------------------------------------------- provenance


# Keys of a dataset's metadata.json that say when and how fast it was written, not what it holds:
# left out of its hash, so the same data collected again hash the same.
VOLATILE_METADATA = frozenset({"created", "collect_cpu_s", "collect_wall_s"})


def _stable_metadata(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _stable_metadata(v) for k, v in value.items() if k not in VOLATILE_METADATA}
    if isinstance(value, list):
        return [_stable_metadata(v) for v in value]
    return value


def dataset_sha256(dataset_id: str) -> str:
    """SHA-256 over a dataset's data: each file's relative name and contents in sorted order, a
    ``metadata.json`` as canonical JSON without its creation time and collection timings."""
    from ctrlbox.learned.datasets import dataset_path

    root = dataset_path(dataset_id) / "data"
    digest = hashlib.sha256()
    for file in sorted(p for p in root.rglob("*") if p.is_file()):
        digest.update(str(file.relative_to(root)).encode() + b"\0")
        if file.name == "metadata.json":
            try:
                meta = _stable_metadata(json.loads(file.read_text()))
                digest.update(json.dumps(meta, sort_keys=True).encode())
                continue
            except (ValueError, UnicodeDecodeError):
                pass  # not JSON: hashed as bytes, like any other file
        with open(file, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


# The committed result folders: `git status` ignores them when it decides if the code is dirty.
RESULTS_PATHSPEC = (":(exclude)analysis/results", ":(exclude)report")


def code_version(root: Path | None = None) -> dict[str, str]:
    """ctrlbox's and torch's versions, the CPU, and the git commit of the checkout (if it is
    one; ``+dirty`` when code differs from it, changes to the result folders aside)."""
    from importlib.metadata import PackageNotFoundError, version

    def ver(name: str) -> str:
        try:
            return version(name)
        except PackageNotFoundError:
            return "unknown"

    here = root or Path(__file__).resolve().parent.parent  # the checkout's root
    commit = "unknown"
    try:
        commit = (
            subprocess.run(
                ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10
            ).stdout.strip()
            or "unknown"
        )
        dirty = subprocess.run(  # results are data, not code: their changes do not count
            ["git", "status", "--porcelain", "--untracked-files=no", "--", ".", *RESULTS_PATHSPEC],
            cwd=here,
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
        if dirty and commit != "unknown":
            commit += "+dirty"
    except (OSError, subprocess.SubprocessError):
        pass
    return {
        "ctrlbox": ver("ctrlbox"),
        "torch": ver("torch"),
        "python": platform.python_version(),
        "git_commit": commit,
        "cpu": cpu_model(),
    }


def cpu_model() -> str:
    """The CPU's model name and whether it has bf16 matrix units (bf16 results depend on them)."""
    name = platform.processor() or platform.machine()
    flags: set[str] = set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                name = value.strip()
            elif key.strip() == "flags":
                flags = set(value.split())
                break
    except OSError:
        pass
    units = [f for f in ("avx512_bf16", "amx_bf16") if f in flags]
    return f"{name} ({', '.join(units) or 'no bf16 units'})"


# ---------------------------------------------------------------------- one cell


def run_cell(job: CellJob, on_epoch: Callable[[dict], None] | None = None) -> dict[str, Any]:
    """Train and evaluate one cell (resuming its checkpoint), write its result file, return it.

    The same function runs in a pool process and in a Ray task.
    """
    import torch

    from ctrlbox.learned.train import TrainConfig, train

    torch.set_num_threads(1)
    cell, budget = job.cell, job.budget
    ckpt = Path(job.checkpoint)
    resume = (ckpt / "config.json").is_file()
    if ckpt.exists() and not resume:  # a folder without a checkpoint: nothing to keep
        shutil.rmtree(ckpt)
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    marker = running_marker(ckpt)
    marker.write_text(str(os.getpid()))
    cfg = TrainConfig(
        model=cell["model"],
        dataset=job.dataset_id,
        out=str(ckpt),
        epochs=budget["epochs"],
        steps_per_epoch=budget["steps_per_epoch"],
        warmup_steps=budget["warmup_steps"],
        seed=cell["seed"],
        device=job.device,
        compat=cell["compat"],
        eval_episodes=budget["eval_episodes"],
        model_options=dict(cell["model_options"]),
        batch_size=int(cell.get("batch_size", 0)),
        precision=job.precision,
        threads=1,
    )
    # The released code evaluated one episode a forward pass; its DLSTM's recurrence runs across
    # the batch, so a batched evaluation would not be the released model's behaviour.
    eval_batch = 1 if cell["compat"] == "release" else None
    started = time.time()
    total = budget["epochs"] * budget["steps_per_epoch"]
    every = max(1, total // 10)

    def progress(step: int, loss: float) -> None:  # a line per 10 %: the log shows it is alive
        if step % every == 0:
            print(
                f"  {cell['id']}: step {step}/{total}, loss {loss:.5f}", file=sys.stderr, flush=True
            )

    def epoch_done(row: dict) -> None:
        print(
            f"  {cell['id']}: epoch {row['epoch']}/{budget['epochs']}, return "
            f"{row['return_mean']:.3f} ± {row['return_std']:.3f}, "
            f"{row['steps_per_second']:.1f} steps/s",
            file=sys.stderr,
            flush=True,
        )
        if on_epoch is not None:
            on_epoch(row)

    try:
        curve = train(
            cfg, resume=resume, on_step=progress, on_epoch=epoch_done, eval_batch_size=eval_batch
        )
    finally:
        marker.unlink(missing_ok=True)
    last = curve[-1]
    returns = last["returns"]
    import numpy as np

    result = {
        "format": RESULT_FORMAT,
        "cell": cell,
        "budget": budget,
        "dataset": {"id": job.dataset_id, "sha256": job.dataset_sha256},
        "returns": returns,
        "mean": float(np.mean(returns)),
        "std": float(np.std(returns)),
        "train_seconds": float(sum(r["train_seconds"] for r in curve)),
        "train_cpu_seconds": float(sum(r.get("train_cpu_seconds", 0.0) for r in curve)),
        "eval_seconds": float(last.get("eval_seconds", 0.0)),
        "steps_per_second": float(np.mean([r["steps_per_second"] for r in curve])),
        "precision": last.get("precision", job.precision),
        "device": job.device,
        "learning_curve": [{k: v for k, v in r.items() if k != "returns"} for r in curve],
        "code": job.code,
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime()),
        "wall_seconds_this_run": time.time() - started,
    }
    write_json(job.result_path, result, indent=1)
    return result


# ---------------------------------------------------------------------- the grid


def make_jobs(
    experiment: Experiment,
    cells: Iterable[Cell],
    budget: Budget,
    results: Path,
    runs: Path,
    device: str,
    precision: str,
    force: bool = False,
) -> tuple[list[CellJob], list[Cell], dict[str, list[Cell]]]:
    """The jobs to run, the cells skipped because their result exists in any precision (unless
    ``force``: then they train again, in ``precision``), and the cells that wait for a dataset not
    collected yet (by dataset id)."""
    from ctrlbox.learned.datasets import DatasetError
    from ctrlbox.learned.train import PRECISIONS

    code = code_version()
    checksums: dict[str, str | None] = {}
    jobs, skipped = [], []
    waiting: dict[str, list[Cell]] = {}
    for cell in cells:
        path = result_path(results, budget, cell, precision)
        done = any(read_result(result_path(results, budget, cell, p)) for p in PRECISIONS)
        if done and not force:
            skipped.append(cell)
            continue
        spec = experiment.datasets[cell.dataset]
        if spec.id not in checksums:
            try:
                checksums[spec.id] = dataset_sha256(spec.id)
            except DatasetError:
                checksums[spec.id] = None
        if checksums[spec.id] is None:
            waiting.setdefault(spec.id, []).append(cell)
            continue
        ckpt = checkpoint_path(runs, budget, cell, precision)
        if force and ckpt.exists():
            shutil.rmtree(ckpt)
        jobs.append(
            CellJob(
                cell=cell.as_dict(),
                budget=budget.as_dict(),
                dataset_id=spec.id,
                dataset_sha256=str(checksums[spec.id]),
                result_path=str(path),
                checkpoint=str(ckpt),
                device=device,
                precision=precision,
                code=code,
            )
        )
    return jobs, skipped, waiting


# ---------------------------------------------------------------------- datasets


def collect_command(spec: DatasetSpec, experiment: Experiment, executable: str) -> list[str]:
    """The ``ctrlbox collect`` command line that makes dataset ``spec``."""
    cmd = [executable, "collect", "--task", spec.task, "--behavior", spec.behavior]
    cmd += ["--name", spec.name, "--quality", spec.quality]
    if spec.episodes is not None and spec.quality == "expert":
        cmd += ["--episodes", str(spec.episodes)]
    for key, value in spec.options.items():
        flag = "--" + key.replace("_", "-")
        if key == "ppo_policy":
            value = experiment.datasets[value].id
        for item in value if isinstance(value, list) else [value]:
            cmd += [flag, str(item)]
    return cmd


def datasets_in_order(experiment: Experiment, keys: Iterable[str]) -> list[DatasetSpec]:
    """The datasets ``keys`` and those they depend on, each after its dependency."""
    order: list[DatasetSpec] = []

    def visit(key: str) -> None:
        spec = experiment.datasets[key]
        dep = spec.depends_on()
        if dep is not None:
            visit(dep)
        if spec not in order:
            order.append(spec)

    for key in keys:
        visit(key)
    return order
