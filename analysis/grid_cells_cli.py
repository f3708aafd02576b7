"""``ctrlbox grid probe | rig | ship``: what is done with finished cells (registered on the
``grid`` command group by analysis/grid_cli.py)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from ctrlbox.analysis.grid_options import (
    BudgetOpt,
    FileArg,
    OnlyOpt,
    PrecisionOpt,
    ResultsOpt,
    RunsOpt,
    load_with_budget,
)
from ctrlbox.cli_output import err_console, fail
from ctrlbox.learned.train import DEFAULT_PRECISION


def probe_cmd(
    file: FileArg,
    budget: BudgetOpt = "cpu",
    only: OnlyOpt = None,
    seed: Annotated[
        list[int], typer.Option(help="Probe the cells of this seed (repeat for more).")
    ] = [0],  # noqa: B006 - typer reads the default, nothing mutates it
    precision: PrecisionOpt = DEFAULT_PRECISION,
    force: Annotated[bool, typer.Option(help="Probe again cells that have probes.")] = False,
    results: ResultsOpt = Path("analysis/results"),
    runs: RunsOpt = Path("runs/grid"),
) -> None:
    """Phase portraits, the return-to-go sweep and (DLSTM) window against streaming returns of
    finished cells, for the report.

    Needs the cells' checkpoints in RUNS; writes RESULTS/BUDGET/probes/CELL.json.
    Example: ctrlbox grid probe experiments/paper.toml --only expert
    """
    from ctrlbox.analysis.grid import finished_cell, run_folder
    from ctrlbox.analysis.probes import probe_cell
    from ctrlbox.analysis.result_files import DamagedFileError, load_probe
    from ctrlbox.controllers.base import ControllerError
    from ctrlbox.learned.checkpoint import CheckpointError

    experiment, chosen = load_with_budget(file, budget)
    done = skipped = 0
    for cell in experiment.select(only):
        if cell.seed not in seed:
            continue
        result, ckpt = finished_cell(results, runs, chosen, cell, precision)
        if result is None:
            skipped += 1
            continue
        folder = run_folder(chosen, result.get("precision", "fp32"))
        out = results / folder / "probes" / f"{cell.id}.json"
        try:
            if load_probe(out) is not None and not force:
                continue
        except DamagedFileError as exc:
            err_console.print(
                f"[yellow]warning:[/] damaged {exc}; {cell.id} is probed again (replacing it)",
                soft_wrap=True,
                highlight=False,
            )
        started = time.perf_counter()
        try:
            probe = probe_cell(result, ckpt, out)
        except (CheckpointError, ControllerError) as exc:  # nothing written for this cell
            kept = f"the {done} cells probed before it are written" if done else "no probe written"
            fail(
                f"{cell.id}: {exc}; {kept}: run the cell again (ctrlbox grid run {file} --only "
                f"'{cell.id}' --force), then probe again",
                code=1,
            )
        rtg = ", ".join(f"{p['target_return']:.2f}→{p['mean']:.2f}" for p in probe.get("rtg", []))
        if "streaming" in probe:
            w, st = probe["streaming"]["window"], probe["streaming"]["streaming"]
            rtg += f"; window {w['mean']:.3f}, streaming {st['mean']:.3f}"
        err_console.print(f"{cell.id}: {rtg} ({time.perf_counter() - started:.0f} s)")
        done += 1
    err_console.print(
        f"probed {done} cells; {skipped} without a result or a checkpoint were left out"
    )


def rig_cmd(
    file: FileArg,
    budget: BudgetOpt = "cpu",
    only: Annotated[str | None, typer.Option(help="Only rows whose name holds this.")] = None,
    episodes: Annotated[int, typer.Option(min=1, help="Episodes per row and seed.")] = 30,
    cell_seed: Annotated[
        list[int] | None,
        typer.Option(min=0, help="Only these seeds of each row's cell (repeatable)."),
    ] = None,
    seed: Annotated[
        int, typer.Option(help="Seed of the emulator's start offsets (the same for every row).")
    ] = 0,
    workers: Annotated[
        int, typer.Option(min=1, max=8, help="Rows run at once, each with its own emulator.")
    ] = 1,
    force: Annotated[
        bool, typer.Option("--force", help="Run again what has a result of as many episodes.")
    ] = False,
    results: ResultsOpt = Path("analysis/results"),
    precision: PrecisionOpt = DEFAULT_PRECISION,
    runs: RunsOpt = Path("runs/grid"),
) -> None:
    """The paper's real-system table on the emulated rig, in real time (RESULTS/rig/ROW.sSEED.json).

    Each row runs its cell's checkpoint, for each of the row's seeds, through --target hw, one
    episode a fresh emulator. A row and seed with a result of at least --episodes episodes is
    skipped (--force runs it again). Run it on a quiet machine: it is a real-time test, and each
    result says how many deadlines were missed and states lost.
    Example: ctrlbox grid rig experiments/paper.toml --episodes 10
    """
    from concurrent.futures import ThreadPoolExecutor

    from ctrlbox.analysis.grid import finished_cell
    from ctrlbox.analysis.result_files import DamagedFileError
    from ctrlbox.analysis.rig import read_row, row_seeds, run_row, write_row

    experiment, chosen = load_with_budget(file, budget)
    rows = [r for r in experiment.rig if not only or only in r["row"]]
    if not rows:
        fail(f"no rig row in {file}" + (f" holds {only!r}" if only else ""))
    cells = {c.id: c for c in experiment.cells}
    jobs = []
    for row in rows:
        for s in row_seeds(row):
            if cell_seed and s not in cell_seed:
                continue
            try:
                done = read_row(results, row["row"], s)
            except DamagedFileError as exc:
                err_console.print(
                    f"[yellow]warning:[/] damaged {exc}; {row['row']}, seed {s} runs again and "
                    "replaces it",
                    soft_wrap=True,
                    highlight=False,
                )
                done = None
            if done and done.get("episodes", 0) >= episodes and not force:
                err_console.print(f"done already: {row['row']}, seed {s} ({done['episodes']} ep.)")
                continue
            _, ckpt = finished_cell(results, runs, chosen, cells[row["cells"][s]], precision)
            if ckpt is None:
                err_console.print(
                    f"[yellow]left out:[/] {row['row']}, seed {s}: no checkpoint of "
                    f"{row['cells'][s]} in {runs} "
                    f"(run the cell first: ctrlbox grid run {file} --only '{row['cells'][s]}')"
                )
                continue
            jobs.append((row, s, ckpt))

    def one(job) -> str:
        row, s, ckpt = job
        name = f"{row['row']}, seed {s}"
        started = time.perf_counter()
        try:
            summary = run_row(
                row,
                ckpt,
                episodes,
                seed,
                on_episode=lambda i, r: err_console.print(f"  {name}: episode {i + 1}: {r:.3f}"),
                cell_seed=s,
            )
        except RuntimeError as exc:
            raise RuntimeError(f"{name}: {exc}") from None
        path = write_row(results, summary)
        return (
            f"{name}: {summary['mean']:.3f} ± {summary['std']:.3f} over {episodes} episodes, "
            f"{sum(summary['deadline_misses'])} deadline misses, "
            f"{sum(summary['missed_states'])} lost states ({time.perf_counter() - started:.0f} s)"
            f" -> {path}"
        )

    pool = ThreadPoolExecutor(max_workers=workers)
    try:
        for line in pool.map(one, jobs):
            err_console.print(line)
    except RuntimeError as exc:
        pool.shutdown(cancel_futures=True)  # the rows under way finish and are kept; no new one
        fail(str(exc), code=1)
    pool.shutdown()


def ship_cmd(
    file: FileArg,
    budget: BudgetOpt = "cpu",
    table: Annotated[str, typer.Option(help="The table whose cells are shipped.")] = "pretrained",
    into: Annotated[
        Path | None, typer.Option(help="Folder of the shipped set (default: the package's).")
    ] = None,
    precision: PrecisionOpt = DEFAULT_PRECISION,
    results: ResultsOpt = Path("analysis/results"),
    runs: RunsOpt = Path("runs/grid"),
) -> None:
    """Copy finished cells' weights into ctrlbox's shipped policies (TASK-MODEL, seed 0).

    A cell trained in PRECISION is taken first; one trained only in the other precision next.

    Example: ctrlbox grid ship experiments/pretrained.toml   (after its grid run; make pretrained)
    """
    from ctrlbox.analysis.grid import finished_cell
    from ctrlbox.learned.checkpoint import CheckpointError
    from ctrlbox.learned.pretrained import PRETRAINED_DIR, PretrainedError, ship

    experiment, chosen = load_with_budget(file, budget)
    cells = [c for c in experiment.cells if c.table == table and c.seed == 0]
    if not cells:
        fail(f"no seed-0 cells in table {table!r} of {file}")
    shipped = 0
    for cell in cells:
        result, ckpt = finished_cell(results, runs, chosen, cell, precision)
        if result is None:
            err_console.print(f"[yellow]left out:[/] {cell.id}: no result or no checkpoint yet")
            continue
        summary = {
            "task": cell.task,
            "model": cell.model,
            "dataset": result["dataset"]["id"],
            "dataset_sha256": result["dataset"]["sha256"],
            "budget": chosen.name,
            "steps": chosen.steps,
            "return_mean": result["mean"],
            "return_std": result["std"],
            "episodes": len(result["returns"]),
            "source_cell": cell.id,
            "precision": result.get("precision", "fp32"),
            "git_commit": result["code"]["git_commit"],
        }
        try:
            entry = ship(f"{cell.task}-{cell.model}", ckpt, summary, into or PRETRAINED_DIR)
        except (CheckpointError, PretrainedError) as exc:  # the shipped set is as it was
            fail(f"{cell.id}: {exc}; {shipped} policies shipped before it", code=1)
        err_console.print(
            f"shipped {entry['name']}: {entry['return_mean']:.3f} ± {entry['return_std']:.3f} "
            f"({cell.id})"
        )
        shipped += 1
    err_console.print(f"{shipped} policies in {into or PRETRAINED_DIR}")
