"""The experiment grid: datasets made once, cells trained, evaluated and written as result files.

A cell's result is one JSON file, ``RESULTS/BUDGET/CELL.json``, written atomically when the cell
is done: a killed grid leaves no half result. Its checkpoint folder, ``RUNS/BUDGET/CELL``, holds
the training state after every epoch and every ``CHECKPOINT_EVERY_S`` inside one
(ctrlbox.learned.train), so a rerun resumes a half-trained cell at the step it saved last;
a cell whose result exists is skipped (``force`` trains it again). A cell is locked while it
trains (an exclusive ``flock`` on ``RUNS/BUDGET/.CELL.running``, which holds the trainer's pid):
a second grid on the same folders skips it, naming that pid, and trains the others.

Engines (analysis/grid/engines.py): ``local`` runs the cells on a process pool of ``workers``
processes (spawned, one torch thread each); ``ray`` makes each cell a Ray task (``num_cpus=1``,
``num_gpus=1`` on CUDA), on a local Ray (``ray.init(num_cpus=workers)``, listening on 127.0.0.1
only) or on the cluster at ``ray_address``. A cell is the same function on both, and on the CPU
a seed gives the same weights, so the same result.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ctrlbox.analysis.experiment import Budget, Cell, DatasetSpec, Experiment
from ctrlbox.analysis.records import RESULT_FORMAT, code_version, dataset_sha256
from ctrlbox.analysis.result_files import result_path, run_folder
from ctrlbox.atomic import write_json


def running_marker(checkpoint: Path) -> Path:
    """The file beside a cell's checkpoint folder that holds the pid of the process training it
    (the checkpoint folder itself takes only checkpoint files); that process holds an exclusive
    ``flock`` on it (:func:`lock_cell`), so two grids never train the same cell at once."""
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
    # Train from scratch (``force``): the checkpoint folder goes, once the cell is locked.
    fresh: bool = False
    # Result files (one a precision) whose existence means the cell is done: another grid may
    # have finished it since this job was made; then it is skipped.
    done_if: tuple[str, ...] = ()
    # Trained from code with uncommitted changes, as ``grid run --allow-dirty`` lets it: the
    # result says so (``"allow_dirty": true``) beside the commit's ``+dirty`` mark.
    allow_dirty: bool = False


# ---------------------------------------------------------------------- paths and state


def checkpoint_path(runs: Path, budget: Budget, cell: Cell, precision: str = "fp32") -> Path:
    return runs / run_folder(budget, precision) / cell.id


def read_result(path: Path) -> dict[str, Any] | None:
    """The result at ``path``, or None where there is none or it is damaged (not a result file
    of its schema: :func:`ctrlbox.analysis.result_files.load_result` says what is wrong; the
    report and ``grid status`` name such files)."""
    from ctrlbox.analysis.result_files import DamagedFileError, load_result

    try:
        return load_result(path)
    except DamagedFileError:
        return None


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
    from ctrlbox.learned.choices import PRECISIONS

    for p in dict.fromkeys((precision, *PRECISIONS)):
        result = read_result(result_path(results, budget, cell, p))
        ckpt = checkpoint_path(runs, budget, cell, p)
        if result is not None and (ckpt / "config.json").is_file():
            return result, ckpt
    return None, None


def cell_state(
    results: Path, runs: Path, budget: Budget, cell: Cell, precision: str = "fp32"
) -> dict[str, Any]:
    """done / damaged (a result file that cannot be used: ``error`` says why) / running /
    partial (training saved, nobody training) / missing, with what is known: ``steps`` saved
    (inside an epoch too) and ``epochs`` finished."""
    from ctrlbox.analysis.result_files import DamagedFileError, load_result, read_bytes, read_json

    try:
        result = load_result(result_path(results, budget, cell, precision))
    except DamagedFileError as exc:
        return {"state": "damaged", "error": str(exc)}
    if result is not None:
        return {"state": "done", "result": result}
    ckpt = checkpoint_path(runs, budget, cell, precision)
    steps = 0  # what a half-trained cell has saved (bounded reads: a pipe never blocks)
    with contextlib.suppress(DamagedFileError, AttributeError, TypeError, ValueError):
        steps = max(0, int(read_json(ckpt / "config.json")["meta"].get("step", 0)))
    epochs = steps // budget.steps_per_epoch  # finished epochs
    try:
        pid = max(0, int(read_bytes(running_marker(ckpt), 64) or b"0"))
    except (DamagedFileError, ValueError):
        pid = 0
    if pid and _pid_alive(pid):
        return {"state": "running", "epochs": epochs, "steps": steps, "pid": pid}
    return {"state": "partial" if steps else "missing", "epochs": epochs, "steps": steps}


# ---------------------------------------------------------------------- locks and folders


class CellBusyError(Exception):
    """Another process holds the cell's lock: it is training the cell now."""

    def __init__(self, marker: Path, pid: int) -> None:
        holder = f"pid {pid}" if pid else "another process"
        super().__init__(
            f"{holder} is training it (it holds the lock {marker}); this grid leaves it to that "
            "one: run the same command again once it has ended, and it resumes or skips the cell"
        )
        self.pid = pid


def _pid_in(fd: int) -> int:
    try:
        return int(os.pread(fd, 32, 0).decode().strip() or 0)
    except (OSError, ValueError):
        return 0


def lock_cell(checkpoint: Path) -> int:
    """Lock the cell of ``checkpoint`` for this process: an exclusive ``flock`` on its running
    marker, which then holds this pid. Returns the lock's file descriptor; the lock lasts while
    it is open, and the kernel lets it go when the process ends, however it ends. Raises
    :class:`CellBusyError`, naming the holder's pid, when another process holds it. Release it with
    :func:`unlock_cell`."""
    import fcntl

    marker = running_marker(checkpoint)
    while True:
        fd = os.open(marker, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = _pid_in(fd)
            if not pid:  # the holder has the lock but has not written its pid yet
                time.sleep(0.2)
                pid = _pid_in(fd)
            os.close(fd)
            raise CellBusyError(marker, pid) from None
        except BaseException:
            os.close(fd)
            raise
        # The holder before may have removed the marker between our open and our flock (and a
        # third process made a new one): a lock on a file no longer at that name locks nothing.
        try:
            current = os.stat(marker).st_ino
        except FileNotFoundError:
            current = None
        if current == os.fstat(fd).st_ino:
            os.ftruncate(fd, 0)
            os.pwrite(fd, str(os.getpid()).encode(), 0)
            return fd
        os.close(fd)


def unlock_cell(checkpoint: Path, fd: int) -> None:
    """Release :func:`lock_cell`'s lock: the marker goes (while still locked), then the lock."""
    try:
        running_marker(checkpoint).unlink(missing_ok=True)
    finally:
        os.close(fd)


def unwritable_folder(jobs: Iterable[CellJob]) -> str | None:
    """Why the first folder the jobs write to cannot be written (made where missing, then a
    temporary file made and removed in it: this finds what permissions alone do not, e.g. as
    root), as an error line naming the folder and what to do; None when all can."""
    import tempfile

    folders: dict[Path, str] = {}
    for job in jobs:
        folders.setdefault(Path(job.result_path).parent, "--results")
        folders.setdefault(Path(job.checkpoint).parent, "--runs")
    for folder, flag in folders.items():
        kind = "results" if flag == "--results" else "checkpoints"
        try:
            folder.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=folder, prefix=".write-test-"):
                pass
        except OSError as exc:
            why = exc.strerror or type(exc).__name__
            return (
                f"cannot write the {kind} folder {folder} ({why}); nothing was trained: give "
                f"{flag} a folder you can write to"
            )
    return None


# ---------------------------------------------------------------------- one cell


def run_cell(job: CellJob, on_epoch: Callable[[dict], None] | None = None) -> dict[str, Any]:
    """Train and evaluate one cell (resuming its checkpoint), write its result file, return it.

    The same function runs in a pool process and in a Ray task. The cell is locked from before
    its checkpoint folder is touched until its result is written (:func:`lock_cell`). A cell
    whose lock another process holds, or whose result another grid wrote since the job was
    made, is left alone: the return is then ``{"skipped": why}``.
    """
    ckpt = Path(job.checkpoint)
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    try:
        lock = lock_cell(ckpt)
    except CellBusyError as busy:
        return {"skipped": str(busy)}
    try:
        done = next((path for path in job.done_if if read_result(Path(path)) is not None), None)
        if done is not None:
            return {"skipped": f"another grid finished it meanwhile: {done}"}
        if job.fresh and ckpt.exists():
            shutil.rmtree(ckpt)
        return _train_cell(job, on_epoch)
    finally:
        unlock_cell(ckpt, lock)


def _train_config(job: CellJob) -> Any:
    """The TrainConfig of a job's cell (its checkpoint folder cleared where it holds none)."""
    from ctrlbox.learned.train import TrainConfig

    cell, budget = job.cell, job.budget
    ckpt = Path(job.checkpoint)
    resume = (ckpt / "config.json").is_file()
    if ckpt.exists() and not resume:  # a folder without a checkpoint: nothing to keep
        shutil.rmtree(ckpt)
    return TrainConfig(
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


def _eval_batch(job: CellJob) -> int | None:
    # The released code evaluated one episode a forward pass; its DLSTM's recurrence runs across
    # the batch, so a batched evaluation would not be the released model's behaviour.
    return 1 if job.cell["compat"] == "release" else None


class _Progress:
    """A line per 10 % of a cell's (or pack's) training, with its pace; one per epoch."""

    def __init__(self, name: str, budget: dict, on_epoch: Callable[[dict], None] | None) -> None:
        self.name, self.budget, self.on_epoch = name, budget, on_epoch
        self.total = budget["epochs"] * budget["steps_per_epoch"]
        self.every = max(1, self.total // 10)
        self.first: list[tuple[int, float]] = []  # (step, time) of the first step trained here

    def step(self, step: int, loss: float) -> None:  # a line per 10 %: the log shows it lives
        now = time.perf_counter()
        if not self.first:
            self.first.append((step, now))
        if step % self.every == 0:
            print(
                f"  {self.name}: step {step}/{self.total}, loss {loss:.5f}{self.pace(step, now)}",
                file=sys.stderr,
                flush=True,
            )

    def pace(self, step: int, now: float) -> str:
        """``, 2.1 steps/s, ~29 min 10 s left`` from the steps this process trained (a resumed
        cell counts only those), or nothing before there are any."""
        from ctrlbox.console import duration

        step0, t0 = self.first[0]
        if step <= step0 or now <= t0:
            return ""
        rate = (step - step0) / (now - t0)
        left = duration((self.total - step) / rate)
        return f", {rate:.1f} steps/s, ~{left} left of its training"

    def epoch(self, name: str, row: dict) -> None:
        print(
            f"  {name}: epoch {row['epoch']}/{self.budget['epochs']}, return "
            f"{row['return_mean']:.3f} ± {row['return_std']:.3f}, "
            f"{row['steps_per_second']:.1f} steps/s",
            file=sys.stderr,
            flush=True,
        )
        if self.on_epoch is not None:
            self.on_epoch(row)


def _write_result(
    job: CellJob, curve: list[dict], started: float, pack: list[str] | None = None
) -> dict[str, Any]:
    """The cell's result file from its learning curve (written atomically); returned.

    A cell trained in a pack says so: ``pack`` holds the pack's size and cells, and
    ``train_cpu_seconds`` is the cell's share of the pack's CPU time (each epoch's rows carry
    ``pack_size`` and the pack's ``pack_train_cpu_seconds``)."""
    import numpy as np

    last = curve[-1]
    returns = last["returns"]
    result = {
        "format": RESULT_FORMAT,
        "cell": job.cell,
        "budget": job.budget,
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
        **({"allow_dirty": True} if job.allow_dirty else {}),
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime()),
        "wall_seconds_this_run": time.time() - started,
    }
    if pack is not None:
        result["pack"] = {"size": len(pack), "cells": pack}
    write_json(job.result_path, result, indent=1)
    return result


def _train_cell(job: CellJob, on_epoch: Callable[[dict], None] | None) -> dict[str, Any]:
    """:func:`run_cell`'s work, the cell locked."""
    import torch

    from ctrlbox.learned.train import train

    torch.set_num_threads(1)
    cfg = _train_config(job)
    started = time.time()
    progress = _Progress(job.cell["id"], job.budget, on_epoch)
    curve = train(
        cfg,
        resume=(Path(cfg.out) / "config.json").is_file(),
        on_step=progress.step,
        on_epoch=lambda row: progress.epoch(job.cell["id"], row),
        eval_batch_size=_eval_batch(job),
    )
    return _write_result(job, curve, started)


def pack_key(job: CellJob) -> tuple:
    """Cells with equal keys can train in one pack: the same model, model options, compat and
    batch size, the same task (so the same observation and action sizes), budget, device and
    precision; seeds and datasets differ."""
    cell = job.cell
    return (
        cell["model"],
        cell["compat"],
        json.dumps(cell.get("model_options", {}), sort_keys=True),
        int(cell.get("batch_size", 0)),
        cell["task"],
        json.dumps(job.budget, sort_keys=True),
        job.device,
        job.precision,
    )


def pack_jobs(jobs: Iterable[CellJob], size: int) -> list[tuple[CellJob, ...]]:
    """The jobs in packs of at most ``size`` cells of one :func:`pack_key`, in the order of each
    pack's first cell (``size`` 1: a pack a cell). Cells on CUDA are not packed."""
    if size < 1:
        raise ValueError(f"a pack holds at least one cell, got {size}")
    groups: dict[tuple, list[CellJob]] = {}
    for job in jobs:
        key = pack_key(job) if job.device == "cpu" else (id(job),)
        groups.setdefault(key, []).append(job)
    packs = []
    for group in groups.values():
        packs += [tuple(group[i : i + size]) for i in range(0, len(group), size)]
    return packs


def run_pack(jobs: tuple[CellJob, ...] | list[CellJob]) -> list[dict[str, Any]]:
    """Train and evaluate a pack of cells in this process as one ensemble
    (:mod:`ctrlbox.learned.pack`), write each one's result file; the results, in ``jobs``' order.

    Each cell is locked as :func:`run_cell` locks it; a cell another process holds, or that
    another grid finished meanwhile, is left out (its result ``{"skipped": why}``) and the others
    train. A pack of one is :func:`run_cell`.
    """
    if len(jobs) == 1:
        return [run_cell(jobs[0])]
    results: list[dict[str, Any] | None] = [None] * len(jobs)
    locks: dict[int, int] = {}
    try:
        for i, job in enumerate(jobs):
            ckpt = Path(job.checkpoint)
            ckpt.parent.mkdir(parents=True, exist_ok=True)
            try:
                locks[i] = lock_cell(ckpt)
            except CellBusyError as busy:
                results[i] = {"skipped": str(busy)}
                continue
            done = next((path for path in job.done_if if read_result(Path(path)) is not None), None)
            if done is not None:
                results[i] = {"skipped": f"another grid finished it meanwhile: {done}"}
                unlock_cell(ckpt, locks.pop(i))
                continue
            if job.fresh and ckpt.exists():
                shutil.rmtree(ckpt)
        active = sorted(locks)
        if active:
            trained = _train_pack([jobs[i] for i in active])
            for i, result in zip(active, trained, strict=True):
                results[i] = result
    finally:
        for i, fd in locks.items():
            unlock_cell(Path(jobs[i].checkpoint), fd)
    return [r if r is not None else {"skipped": "not trained"} for r in results]


def _train_pack(jobs: list[CellJob]) -> list[dict[str, Any]]:
    """:func:`run_pack`'s work, its cells locked."""
    import torch

    from ctrlbox.learned.pack import train_pack

    torch.set_num_threads(1)
    cfgs = [_train_config(job) for job in jobs]
    started = time.time()
    ids = [job.cell["id"] for job in jobs]
    progress = _Progress(f"pack of {len(jobs)} ({ids[0]}, ...)", jobs[0].budget, None)
    curves = train_pack(
        cfgs,
        resume=True,  # each cell with a checkpoint goes on from it
        on_step=lambda step, losses: progress.step(step, sum(losses) / len(losses)),
        on_epoch=lambda i, row: progress.epoch(ids[i], row),
        eval_batch_size=_eval_batch(jobs[0]),
    )
    return [
        _write_result(job, curve, started, pack=ids)
        for job, curve in zip(jobs, curves, strict=True)
    ]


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
    allow_dirty: bool = False,
) -> tuple[list[CellJob], list[Cell], dict[str, list[Cell]]]:
    """The jobs to run, the cells skipped because their result exists in any precision (unless
    ``force``: then they train again, in ``precision``), and the cells that wait for a dataset not
    collected yet (by dataset id). ``allow_dirty``: the jobs' results say they were trained from
    code with uncommitted changes, where the checkout has some."""
    from ctrlbox.learned.choices import PRECISIONS
    from ctrlbox.learned.datasets import DatasetError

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
        done_if = (
            () if force else tuple(str(result_path(results, budget, cell, p)) for p in PRECISIONS)
        )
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
                fresh=force,  # its checkpoint goes in the worker, once the cell is locked
                done_if=done_if,
                allow_dirty=allow_dirty and code["git_commit"].endswith("+dirty"),
            )
        )
    return jobs, skipped, waiting


# ---------------------------------------------------------------------- datasets


def collect_command(spec: DatasetSpec, experiment: Experiment, executable: str) -> list[str]:
    """The ``ctrlbox collect`` command line that makes dataset ``spec``."""
    cmd = [executable, "collect", "--task", spec.task, "--behavior", spec.behavior]
    cmd += ["--name", spec.name, "--quality", spec.quality]
    if spec.episodes is not None and spec.quality != "replay":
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
