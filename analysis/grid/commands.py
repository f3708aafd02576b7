"""``ctrlbox grid``: make an experiment's datasets, run its cells, show how far it is (a plugin).

ctrlbox grid datasets experiments/paper.toml
nice -n 19 ctrlbox grid run experiments/paper.toml --budget cpu --only expert --workers 2
ctrlbox grid status experiments/paper.toml --budget cpu
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from ctrlbox.analysis.grid.finished import (  # on finished cells
    probe_cmd,
    rig_cmd,
    ship_cmd,
    verify_cmd,
)
from ctrlbox.analysis.grid.options import (
    BudgetOpt,
    FileArg,
    OnlyOpt,
    PrecisionOpt,
    ResultsOpt,
    RunsOpt,
    load_or_fail,
    load_with_budget,
    only_flags,
    select_or_fail,
)
from ctrlbox.console import err_console, fail
from ctrlbox.learned.train import DEFAULT_PRECISION, PRECISIONS

# Cells a worker trains at once as one ensemble (``grid run --pack``), where they share a shape.
DEFAULT_PACK = 3

grid = typer.Typer(
    help="The experiment grid: datasets, training and evaluation cells, result files.",
    no_args_is_help=True,
    add_completion=False,
)


def _ctrlbox() -> str:
    exe = Path(sys.executable).with_name("ctrlbox")
    return str(exe) if exe.exists() else (shutil.which("ctrlbox") or "ctrlbox")


@grid.command("datasets")
def datasets_cmd(
    file: FileArg,
    only: OnlyOpt = None,
    dry_run: Annotated[bool, typer.Option(help="Print the commands, run nothing.")] = False,
    results: ResultsOpt = Path("analysis/results"),
) -> None:
    """Collect the datasets the experiment's cells need; existing ones are reused.

    Each dataset's statistics (size, returns, state coverage, phase portraits) go to
    RESULTS/datasets/KEY.json for the report.
    Example: ctrlbox grid datasets experiments/paper.toml
    """
    from ctrlbox.analysis.dataset_stats import write_dataset_stats
    from ctrlbox.analysis.grid.cells import collect_command, datasets_in_order
    from ctrlbox.analysis.records import dataset_sha256
    from ctrlbox.analysis.result_files import DamagedFileError, load_dataset_stats
    from ctrlbox.learned.datasets import DatasetError, dataset_info

    def measure(spec) -> None:
        sha = dataset_sha256(spec.id)
        stats = results / "datasets" / f"{spec.key}.json"
        try:
            existing = load_dataset_stats(stats)
        except DamagedFileError as exc:
            err_console.print(f"[yellow]warning:[/] damaged {exc}; measured again", soft_wrap=True)
            existing = None
        if existing is not None and existing.get("sha256") == sha:
            return
        write_dataset_stats(results, spec.key, spec.id, sha)
        err_console.print(f"  statistics: {stats}")

    experiment = load_or_fail(file)
    keys = list(dict.fromkeys(c.dataset for c in select_or_fail(experiment, only, file)))
    for spec in datasets_in_order(experiment, keys):
        try:
            info = dataset_info(spec.id)
        except DatasetError:
            info = None
        if info is not None:
            err_console.print(
                f"[green]exists[/] {spec.id}: {info['episodes']} episodes, "
                f"return {info['return_mean']:.3f}"
            )
            if spec.episodes and spec.quality == "expert" and info["episodes"] != spec.episodes:
                err_console.print(
                    f"[yellow]note:[/] {spec.id} has {info['episodes']} episodes, the file "
                    f"asks {spec.episodes}; remove it to collect it again"
                )
            if not dry_run:
                measure(spec)
            continue
        cmd = collect_command(spec, experiment, _ctrlbox())
        err_console.print(f"[bold]collect[/] {spec.id}: {' '.join(cmd[1:])}")
        if dry_run:
            continue
        started = time.perf_counter()
        code = subprocess.run(cmd).returncode
        if code:
            fail(f"collecting {spec.id} failed (exit {code}); the command is above", code=code)
        err_console.print(f"  done in {time.perf_counter() - started:.0f} s")
        measure(spec)


@grid.command("run")
def run_cmd(
    file: FileArg,
    budget: BudgetOpt = "cpu",
    only: OnlyOpt = None,
    engine: Annotated[str, typer.Option(help="local (a process pool) or ray.")] = "local",
    workers: Annotated[int, typer.Option(min=1, help="Cells run at once (one core each).")] = 1,
    pack: Annotated[
        int,
        typer.Option(
            help="Up to this many cells of one model, shape and budget (seeds, datasets of one "
            "task) train in one worker as one batched ensemble; 1: a cell a worker.",
        ),
    ] = DEFAULT_PACK,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "cpu",
    precision: PrecisionOpt = DEFAULT_PRECISION,
    ray_address: Annotated[
        str | None, typer.Option(help="An existing Ray cluster (engine ray), e.g. auto.")
    ] = None,
    force: Annotated[
        bool,
        typer.Option(
            help="Train cells again whose result exists (in --precision; a cell done in one "
            "precision is otherwise skipped in the other)."
        ),
    ] = False,
    allow_dirty: Annotated[
        bool,
        typer.Option(
            help="Train although the code has uncommitted changes (results aside); each result "
            'then records "allow_dirty": true beside its commit\'s +dirty mark.'
        ),
    ] = False,
    results: ResultsOpt = Path("analysis/results"),
    runs: RunsOpt = Path("runs/grid"),
) -> None:
    """Train and evaluate the experiment's cells; each writes RESULTS/BUDGET/CELL.json.

    A result names the commit of the code that made it: the grid refuses to train code with
    uncommitted changes (changes to the result folders aside) unless --allow-dirty is given.

    A cell whose result exists is skipped; a killed grid resumes each cell where it saved last
    (each epoch's end, and inside an epoch as often as `ctrlbox train --help` says).
    Cells of one model, shape and budget train in packs (--pack) as one ensemble: each writes
    its own checkpoint and result, as alone, with its share of the pack's CPU time.
    Two grids on the same folders share the work: a cell that another one trains is skipped.
    Run long grids at low priority: nice -n 19 ctrlbox grid run FILE --workers 2.
    Example: ctrlbox grid run experiments/paper.toml --budget quick --only expert
    """
    import os

    from rich.markup import escape

    from ctrlbox.analysis.grid.cells import make_jobs, unwritable_folder
    from ctrlbox.analysis.grid.engines import EngineError, run_jobs
    from ctrlbox.console import exit_on_sigterm
    from ctrlbox.learned.train import resolve_device, resolve_precision

    if workers < 1:  # typer's min=1 says so first on the command line
        fail(f"--workers must be at least 1 (cells run at once), got {workers}")
    if pack < 1:
        fail(f"--pack must be at least 1 (cells a worker trains at once), got {pack}")
    if engine not in ("local", "ray"):
        fail(f"unknown engine {engine!r}; valid engines: local, ray")
    if ray_address and engine != "ray":
        fail("--ray-address needs --engine ray")
    try:
        device = resolve_device(device)
    except ValueError as exc:
        fail(str(exc))
    used, note = resolve_precision(precision, device)
    if note:
        err_console.print(f"[yellow]note:[/] {note}")
    experiment, chosen = load_with_budget(file, budget)
    cells = select_or_fail(experiment, only, file)
    jobs, skipped, waiting = make_jobs(
        experiment, cells, chosen, results, runs, device, used, force, allow_dirty
    )
    collect = f"ctrlbox grid datasets {file}" + (f" {only_flags(only)}" if only else "")
    for dataset_id, held in waiting.items():
        err_console.print(
            f"[yellow]waiting:[/] {len(held)} cells need dataset {dataset_id}, not collected yet "
            f"({collect})",
            soft_wrap=True,
            highlight=False,
        )
    if waiting and not jobs and not skipped:
        needed = ", ".join(waiting)
        fail(
            f"no dataset of the selected cells exists yet ({needed}): collect "
            f"{'it' if len(waiting) == 1 else 'them'} with {collect}, then run this again",
            code=2,
        )
    problem = unwritable_folder(jobs)  # now, not after the first cell has trained
    if problem:
        fail(escape(problem))
    if jobs and jobs[0].code["git_commit"].endswith("+dirty") and not allow_dirty:
        from ctrlbox.analysis.records import SOURCE_ROOT, changed_code

        changed = changed_code()
        named = ", ".join(changed[:3]) + (f" and {len(changed) - 3} more" if changed[3:] else "")
        fail(
            f"the code in {SOURCE_ROOT} has uncommitted changes ({named or 'see git status'}), "
            f"so no result could name the commit that made it; nothing was trained: commit "
            f"them or set them aside (git stash), or give --allow-dirty to train anyway (each "
            f'result then records "allow_dirty": true)',
            code=2,
        )
    cores = os.cpu_count() or 1
    if workers > cores and not ray_address and len(jobs) > cores:
        err_console.print(
            f"[yellow]note:[/] --workers {workers} is more than the {cores} cores here: the cells "
            "share them (each trains on one thread)"
        )
    from ctrlbox.analysis.grid.cells import pack_jobs

    packs = pack_jobs(jobs, pack)
    packed = f" in {len(packs)} packs (--pack {pack})" if len(packs) < len(jobs) else ""
    err_console.print(
        f"{len(cells)} cells at budget {chosen.name} ({chosen.steps} steps each): "
        f"{len(skipped)} done already, {len(jobs)} to run{packed} on {engine} with {workers} "
        "worker(s)"
    )
    rows: list[tuple[str, str, str, str]] = []
    started = time.perf_counter()

    def on_done(job, result, error) -> None:
        n = len(rows) + 1
        if error:
            rows.append((job.cell["id"], "failed", error, ""))
            err_console.print(f"[red][{n}/{len(jobs)}] {job.cell['id']} failed:[/] {error}")
            return
        if "skipped" in result:  # another grid trains it, or finished it meanwhile
            rows.append((job.cell["id"], "skipped", result["skipped"], ""))
            err_console.print(
                f"[yellow][{n}/{len(jobs)}] {job.cell['id']} skipped:[/] "
                f"{escape(result['skipped'])}",
                soft_wrap=True,
                highlight=False,
            )
            return
        ret = f"{result['mean']:.3f} ± {result['std']:.3f}"
        cpu = f"{result['train_cpu_seconds']:.0f} s"
        rows.append((job.cell["id"], "done", ret, cpu))
        err_console.print(f"[{n}/{len(jobs)}] {job.cell['id']}: {ret} ({cpu} CPU)")

    terminated_by = exit_on_sigterm()  # SIGTERM and SIGINT: the workers end, then the grid
    try:
        run_jobs(jobs, engine, workers, ray_address, on_done, pack=pack)
    except KeyboardInterrupt:
        err_console.print(
            f"interrupted: {sum(r[1] == 'done' for r in rows)} cells finished and written; "
            "the others resume where they saved last when you run the same command again"
        )
        raise typer.Exit(143 if terminated_by else 130) from None
    except EngineError as exc:
        fail(escape(str(exc)))
    _summary(rows, time.perf_counter() - started, chosen.eval_episodes)
    if any(r[1] == "failed" for r in rows):
        raise typer.Exit(1)


def _summary(rows: list[tuple[str, str, str, str]], wall: float, episodes: int) -> None:
    from rich.table import Table

    if not rows:
        err_console.print("nothing to run: every selected cell has its result")
        return
    table = Table(title=f"grid run: {len(rows)} cells in {wall:.0f} s")
    for col in ("cell", "state", f"return ({episodes} ep.)", "train CPU"):
        table.add_column(col, overflow="fold")
    for row in rows:
        table.add_row(*row)
    Console(stderr=True).print(table)


@grid.command("status")
def status_cmd(
    file: FileArg,
    budget: BudgetOpt = "cpu",
    only: OnlyOpt = None,
    precision: PrecisionOpt = DEFAULT_PRECISION,
    results: ResultsOpt = Path("analysis/results"),
    runs: RunsOpt = Path("runs/grid"),
    json_out: Annotated[bool, typer.Option("--json", help="Print the table as JSON.")] = False,
) -> None:
    """A table of the experiment's cells: done / running / partial / missing / damaged, return,
    CPU time.

    A cell is shown in PRECISION; one not done in it but done (or running) in another
    precision is shown so, with that precision after its return. A damaged result file (one
    that cannot be used) is named under the table, with what is wrong with it.
    Example: ctrlbox grid status experiments/paper.toml --budget cpu
    """
    import json

    from rich import box
    from rich.table import Table

    from ctrlbox.analysis.grid.cells import cell_state

    experiment, chosen = load_with_budget(file, budget)
    cells = select_or_fail(experiment, only, file)

    damaged: dict[str, list[str]] = {}  # cell id -> what is wrong with its result files

    def state_of(cell) -> dict:
        state = {**cell_state(results, runs, chosen, cell, precision), "precision": precision}
        if state["state"] == "damaged":
            damaged.setdefault(cell.id, []).append(state["error"])
        for p in PRECISIONS:
            if p == precision or state["state"] == "done":
                continue
            other = cell_state(results, runs, chosen, cell, p)
            if other["state"] == "damaged":
                damaged.setdefault(cell.id, []).append(other["error"])
            if other["state"] == "done" or (
                other["state"] == "running" and state["state"] != "running"
            ):
                state = {**other, "precision": p}
        return state

    states = [(c, state_of(c)) for c in cells]
    if json_out:
        out = []
        for c, s in states:
            row = {"id": c.id, "table": c.table, "state": s["state"], "precision": s["precision"]}
            if s["state"] == "done":
                res = s["result"]
                row.update(mean=res["mean"], std=res["std"], cpu_s=res["train_cpu_seconds"])
            elif s["state"] != "damaged":
                row.update(epochs=s.get("epochs", 0), steps=s.get("steps", 0))
            if c.id in damaged:
                row["damaged"] = damaged[c.id]
            out.append(row)
        sys.stdout.write(json.dumps(out) + "\n")
        return
    table = Table(
        title=f"{file} at budget {chosen.name} ({chosen.steps} steps a cell)",
        box=box.SIMPLE_HEAD,
        pad_edge=False,
    )
    # The cell id is what a user types next (--only ID): never cut. The tables are sections.
    console = Console()
    wide = console.width >= 92  # else the CPU column goes: 80 columns hold the rest
    table.add_column("cell", overflow="fold")
    for col in ("state", "return", "CPU")[: 3 if wide else 2]:
        table.add_column(col, justify="left" if col == "state" else "right", no_wrap=True)
    colour = {"done": "green", "running": "cyan", "partial": "yellow", "missing": "dim"}
    colour["damaged"] = "red"
    current = None
    for c, s in states:
        if c.table != current:
            if current is not None:
                table.add_section()
            table.add_row(f"[bold]{c.table}[/]")
            current = c.table
        state = s["state"]
        label = f"[{colour[state]}]{state}[/]"
        if state in ("running", "partial"):  # epochs saved, with a saved epoch's part
            label += f" {s['steps'] / chosen.steps_per_epoch:.3g}/{chosen.epochs}"
        ret = cpu = ""
        if state == "done":
            res = s["result"]
            ret = f"{res['mean']:.3f}±{res['std']:.3f}"
            cpu = f"{res['train_cpu_seconds'] / 60:.0f} min"
        if s["precision"] != precision:  # done or running in the other precision
            ret += f" {s['precision']}"
        table.add_row(f"  {c.id}", label, ret, *([cpu] if wide else []))
    console.print(table)
    counts = {k: sum(s["state"] == k for _, s in states) for k in colour}
    if not counts["damaged"]:
        del counts["damaged"]  # the line of a grid without damaged files stays as it was
    console.print(", ".join(f"{v} {k}" for k, v in counts.items()) + f" of {len(states)} cells")
    for cell_id, errors in damaged.items():
        for error in errors:
            err_console.print(
                f"[yellow]warning:[/] damaged result file {error}; restore it (e.g. git checkout "
                f"-- FILE), or delete it and run the cell again: ctrlbox grid run {file} "
                f"--budget {chosen.name} --only '{cell_id}'",
                soft_wrap=True,
                highlight=False,
            )


grid.command("probe")(probe_cmd)
grid.command("rig")(rig_cmd)
grid.command("ship")(ship_cmd)
grid.command("verify")(verify_cmd)
