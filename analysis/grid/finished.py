"""``ctrlbox grid probe | rig | ship``: what is done with finished cells (registered on the
``grid`` command group by analysis/grid/commands.py)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from ctrlbox.analysis.grid.options import (
    BudgetOpt,
    FileArg,
    OnlyOpt,
    PrecisionOpt,
    ResultsOpt,
    RunsOpt,
    load_with_budget,
    only_flags,
    select_or_fail,
    shown_only,
)
from ctrlbox.console import duration, err_console, fail
from ctrlbox.learned.train import DEFAULT_PRECISION


def _time_left(started: float, done: int, total: int, what: str) -> str:
    """``, ~1 min 05 s left of this row`` at the pace since ``started``, or nothing when done."""
    if done >= total or done <= 0:
        return ""
    per = (time.perf_counter() - started) / done
    return f", ~{duration((total - done) * per)} left {what}"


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
    from ctrlbox.analysis.grid.cells import finished_cell
    from ctrlbox.analysis.grid.probes import probe_cell
    from ctrlbox.analysis.result_files import DamagedFileError, load_probe, run_folder
    from ctrlbox.controllers.base import ControllerError
    from ctrlbox.learned.checkpoint import CheckpointError

    experiment, chosen = load_with_budget(file, budget)
    selected = select_or_fail(experiment, only, file)
    cells = [c for c in selected if c.seed in seed]
    if not cells:
        seeds = ", ".join(str(s) for s in sorted({c.seed for c in selected}))
        fail(
            f"no selected cell has seed {', '.join(map(str, seed))}; their seeds: {seeds} "
            "(--seed N, repeatable)"
        )
    done = already = 0
    missing = []  # cells without a result and a checkpoint: nothing to probe
    probe_s: list[float] = []  # seconds each probe took, for the time left
    for index, cell in enumerate(cells):
        result, ckpt = finished_cell(results, runs, chosen, cell, precision)
        if result is None:
            missing.append(cell)
            continue
        folder = run_folder(chosen, result.get("precision", "fp32"))
        out = results / folder / "probes" / f"{cell.id}.json"
        try:
            if load_probe(out) is not None and not force:
                already += 1
                continue
        except DamagedFileError as exc:
            err_console.print(
                f"[yellow]warning:[/] damaged {exc}; {cell.id} is probed again (replacing it)",
                soft_wrap=True,
                highlight=False,
            )
        err_console.print(f"probing {cell.id} ...", highlight=False)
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
        probe_s.append(time.perf_counter() - started)
        rtg = ", ".join(f"{p['target_return']:.2f}→{p['mean']:.2f}" for p in probe.get("rtg", []))
        if "streaming" in probe:
            w, st = probe["streaming"]["window"], probe["streaming"]["streaming"]
            rtg += f"; window {w['mean']:.3f}, streaming {st['mean']:.3f}"
        left = len(cells) - index - 1  # at most this many cells still to probe
        eta = f", at most ~{duration(left * sum(probe_s) / len(probe_s))} left" if left else ""
        err_console.print(f"{cell.id}: {rtg} ({probe_s[-1]:.0f} s{eta})")
        done += 1
    if not missing:
        if done:
            err_console.print(f"probed {done} cells; {already} had their probes already")
        else:
            err_console.print(
                f"done already: all {already} selected cells have their probes (--force probes "
                "them again)"
            )
        return
    everything = {c.id for c in missing} == {c.id for c in selected}
    flags = only_flags(only) if everything else None
    hint = train_hint(file, chosen, missing, flags, results, runs, precision)
    if not done and not already:
        fail(
            f"nothing to probe: none of the {len(missing)} selected cells has a result and a "
            f"checkpoint (in {results} and {runs}); {hint}",
            code=1,
        )
    err_console.print(
        f"probed {done} cells; {already} had their probes already; {len(missing)} without a "
        f"result or a checkpoint were left out ({hint})",
        soft_wrap=True,
        highlight=False,
    )


def train_hint(
    file: Path,
    budget,  # Budget
    missing: list,
    flags: str | None,
    results: Path,
    runs: Path,
    precision: str,
) -> str:
    """What makes the checkpoints of the ``missing`` cells: the ``ctrlbox grid run`` line that
    trains those cells and no other (``flags``, the user's ``--only``, where they select exactly
    these; else an ``--only`` a cell), with --force where a cell has its result but no checkpoint
    (the checkpoints are not committed: a fresh clone has the results alone)."""
    from ctrlbox.analysis.grid.cells import read_result
    from ctrlbox.analysis.result_files import result_path
    from ctrlbox.learned.choices import PRECISIONS

    have_result = [
        c
        for c in missing
        if any(read_result(result_path(results, budget, c, p)) for p in PRECISIONS)
    ]
    if flags is None:
        flags = " ".join(f"--only '{c.id}'" for c in missing)
    cmd = f"ctrlbox grid run {file} --budget {budget.name}" + (f" {flags}" if flags else "")
    if results != Path("analysis/results"):
        cmd += f" --results {results}"
    if runs != Path("runs/grid"):
        cmd += f" --runs {runs}"
    if have_result:
        cmd += f" --precision {precision} --force"
        why = (
            f"{len(have_result)} of them have a result but no checkpoint (checkpoints are not "
            "committed): train them again, which rewrites their result files"
        )
        return f"{why}: {cmd}"
    return f"train them first: {cmd}"


def rig_cmd(
    file: FileArg,
    budget: BudgetOpt = "cpu",
    only: Annotated[
        list[str] | None,
        typer.Option(help="Only rows whose name holds this (repeat it: rows holding any)."),
    ] = None,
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

    from ctrlbox.analysis.experiment import row_seeds
    from ctrlbox.analysis.grid.cells import finished_cell
    from ctrlbox.analysis.grid.rig import read_row, run_row, write_row
    from ctrlbox.analysis.result_files import DamagedFileError

    experiment, chosen = load_with_budget(file, budget)
    rows = [r for r in experiment.rig if not only or any(o in r["row"] for o in only)]
    if not rows:
        names = "; ".join(r["row"] for r in experiment.rig)
        fail(
            f"no rig row in {file}"
            + (f" holds {shown_only(only)}; rows: {names}" if only and names else "")
        )
    cells = {c.id: c for c in experiment.cells}
    jobs = []
    already = 0
    missing: dict[str, object] = {}  # cell id -> cell: rows left out for want of a checkpoint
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
                already += 1
                continue
            _, ckpt = finished_cell(results, runs, chosen, cells[row["cells"][s]], precision)
            if ckpt is None:
                err_console.print(
                    f"[yellow]left out:[/] {row['row']}, seed {s}: no checkpoint of "
                    f"{row['cells'][s]} in {runs}"
                )
                missing[row["cells"][s]] = cells[row["cells"][s]]
                continue
            jobs.append((row, s, ckpt))
    hint = ""
    if missing:
        hint = train_hint(file, chosen, list(missing.values()), None, results, runs, precision)
    if not jobs:
        if not missing and not already:
            fail(f"no seed {', '.join(map(str, cell_seed or []))} in the selected rig rows")
        if missing:
            fail(
                f"nothing to run on the rig: {len(missing)} cells of the selected rows have no "
                f"checkpoint in {runs}"
                + (f" ({already} rows and seeds are done already)" if already else "")
                + f"; {hint}",
                code=1,
            )
        err_console.print(
            f"done already: all {already} selected rows and seeds have results of at least "
            f"{episodes} episodes (--force runs them again)"
        )
        return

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
                on_episode=lambda i, r: err_console.print(
                    f"  {name}: episode {i + 1}/{episodes}: {r:.3f}"
                    + _time_left(started, i + 1, episodes, "of this row")
                ),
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
    if missing:
        err_console.print(
            f"{len(jobs)} rows and seeds run; {len(missing)} cells without a checkpoint were "
            f"left out ({hint})",
            soft_wrap=True,
            highlight=False,
        )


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
    from ctrlbox.analysis.grid.cells import finished_cell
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


def verify_cmd(
    file: FileArg,
    cell_id: Annotated[str, typer.Argument(metavar="CELL", help="The cell's id, as status shows.")],
    budget: BudgetOpt = "cpu",
    precision: Annotated[
        str | None,
        typer.Option(help="Which result to verify where the cell has one in each precision."),
    ] = None,
    allow_other_commit: Annotated[
        bool,
        typer.Option(help="Retrain although HEAD is not the commit the result records."),
    ] = False,
    alpha: Annotated[
        float, typer.Option(min=0.0, max=1.0, help="Significance level of the paired test.")
    ] = 0.01,
    atol: Annotated[
        float,
        typer.Option(min=0.0, help="Mean paired difference (return units) that always passes."),
    ] = 0.01,
    results: ResultsOpt = Path("analysis/results"),
) -> None:
    """Retrain one cell from the inputs its result file records and say whether it reproduces
    the recorded returns (exit 0) or not (exit 1).

    The retraining goes to a temporary folder: the result file and the cell's checkpoint are
    left as they are. Refused (exit 2) when the dataset's SHA-256 is not the recorded one, or
    HEAD is not the recorded commit (--allow-other-commit retrains anyway). The dataset hash,
    budget and cell, and the first logged losses are compared bit for bit; the returns, paired
    by start state, by the rule printed first (a paired t-test at --alpha beyond --atol).
    Example: ctrlbox grid verify experiments/paper.toml stabilize-noise05.bc.paper.s0
    """
    import difflib
    import tempfile

    from rich.markup import escape
    from rich.table import Table

    from ctrlbox.analysis.grid import verify as pv
    from ctrlbox.analysis.grid.cells import CellJob, read_result, run_cell
    from ctrlbox.analysis.records import (
        changed_code,
        code_version,
        cpu_model,
        dataset_sha256,
        head_commit,
    )
    from ctrlbox.analysis.result_files import result_path
    from ctrlbox.learned.datasets import DatasetError
    from ctrlbox.learned.train import PRECISIONS, resolve_device, resolve_precision

    experiment, chosen = load_with_budget(file, budget)
    cells = {c.id: c for c in experiment.cells}
    if cell_id not in cells:
        close = difflib.get_close_matches(cell_id, list(cells), n=3, cutoff=0.5)
        fail(
            f"no cell {cell_id!r} in {file}; "
            + (f"did you mean {', '.join(close)}? " if close else "")
            + f"ctrlbox grid status {file} lists the {len(cells)} cells"
        )
    cell = cells[cell_id]
    if precision is not None and precision not in PRECISIONS:
        fail(f"unknown precision {precision!r}; valid: {', '.join(PRECISIONS)}")
    order = dict.fromkeys((precision or DEFAULT_PRECISION, *PRECISIONS))
    found = [(p, result_path(results, chosen, cell, p)) for p in order]
    found = [(p, path, r) for p, path in found if (r := read_result(path)) is not None]
    if precision is not None:
        found = [f for f in found if f[0] == precision]
    if not found:
        fail(
            f"{cell_id} has no result at budget {chosen.name} in {results}"
            + (f" in {precision}" if precision else "")
            + f": nothing to verify; train it first: ctrlbox grid run {file} --budget "
            f"{chosen.name} --only '{cell_id}'"
            + (f" --results {results}" if results != Path("analysis/results") else "")
        )
    _, recorded_path, recorded = found[0]
    console = err_console
    console.print(f"verifying {cell_id} against {recorded_path}", highlight=False)

    # ---- what must hold before anything trains: the very data, the very code
    dataset_id, recorded_sha = recorded["dataset"]["id"], recorded["dataset"]["sha256"]
    try:
        sha = dataset_sha256(dataset_id)
    except DatasetError:
        sha = None
    if sha is None:
        fail(
            f"dataset {dataset_id} of the result is not here: collect it (ctrlbox grid datasets "
            f"{file} --only '{cell_id}'), then verify again"
        )
    if sha != recorded_sha:
        fail(
            f"dataset {dataset_id} has SHA-256 {sha[:12]}…, the result records "
            f"{recorded_sha[:12]}…: a retraining on other data verifies nothing; collect the "
            "recorded data again (remove the dataset, then ctrlbox grid datasets), or verify a "
            "result trained on this data"
        )
    recorded_commit = recorded["code"]["git_commit"]
    head = head_commit()
    if pv.base_commit(recorded_commit) != head or head == "unknown":
        what = (
            f"the result records commit {recorded_commit}, HEAD is {head}"
            if recorded_commit != "unknown"
            else f"the result records no commit (HEAD is {head})"
        )
        if not allow_other_commit:
            checkout = (
                f"check out {pv.base_commit(recorded_commit)} (git checkout "
                f"{pv.base_commit(recorded_commit)}) and verify again, or "
                if recorded_commit != "unknown"
                else ""
            )
            fail(f"{what}: {checkout}give --allow-other-commit to retrain with this code")
        console.print(f"[yellow]note:[/] {what}; retrained with HEAD's code (--allow-other-commit)")
    if recorded_commit.endswith("+dirty"):
        console.print(
            f"[yellow]note:[/] the result was trained from uncommitted changes to "
            f"{pv.base_commit(recorded_commit)}: HEAD's code may not be the code that trained it"
        )
    if changed_code():
        console.print("[yellow]note:[/] this checkout has uncommitted changes (git status)")

    device = recorded.get("device", "cpu")
    try:
        device = resolve_device(device)
    except ValueError as exc:
        fail(f"the result was trained on {device}: {exc}")
    wanted = recorded.get("precision", "fp32")
    used, note = resolve_precision(wanted, device)
    if note:
        console.print(f"[yellow]note:[/] {note}")

    # ---- retrain, in a temporary folder
    with tempfile.TemporaryDirectory(prefix="ctrlbox-verify-") as tmp:
        job = CellJob(
            cell=dict(recorded["cell"]),
            budget=dict(recorded["budget"]),
            dataset_id=dataset_id,
            dataset_sha256=sha,
            result_path=str(Path(tmp) / f"{cell_id}.json"),
            checkpoint=str(Path(tmp) / "runs" / cell_id),
            device=device,
            precision=used,
            code=code_version(),
        )
        started = time.perf_counter()
        try:
            retrained = run_cell(job)
        except Exception as exc:  # a failed training is one line, not a traceback
            fail(f"retraining {cell_id} failed: {type(exc).__name__}: {escape(str(exc))}", code=1)
    console.print(f"retrained in {time.perf_counter() - started:.0f} s")

    # ---- what must be bit-identical
    out = Console()
    checks: list[tuple[str, bool, str]] = [
        ("dataset sha256", True, f"{sha[:16]}… as recorded"),
    ]
    file_budget, file_cell = chosen.as_dict(), cell.as_dict()
    same_budget = recorded["budget"] == file_budget
    diff_keys = sorted(
        k
        for k in set(file_budget) | set(recorded["budget"])
        if file_budget.get(k) != recorded["budget"].get(k)
    )
    checks.append(
        (
            "budget",
            same_budget,
            "the experiment file's, as recorded"
            if same_budget
            else f"the file's differs in {', '.join(diff_keys)}: retrained with the recorded one",
        )
    )
    same_cell = recorded["cell"] == file_cell
    checks.append(
        (
            "cell (model, options, seed)",
            same_cell,
            "the experiment file's, as recorded"
            if same_cell
            else "the file's differs: retrained with the recorded one",
        )
    )
    same_setting = used == wanted and recorded["code"].get("cpu") == cpu_model()
    losses = pv.first_difference(pv.first_losses(recorded), pv.first_losses(retrained))
    n_losses = len(pv.first_losses(recorded))
    checks.append(
        (
            f"first {n_losses} logged losses",
            losses is None,
            "" if losses is None else f"differ {losses}",
        )
    )
    for name, ok, what in checks:
        mark = "[green]identical[/]" if ok else "[yellow]differs[/]"
        out.print(f"{name}: {mark}" + (f" ({escape(what)})" if what else ""), highlight=False)
    if losses is not None and not same_setting:
        out.print(
            "  (the result was trained on another CPU or precision: its losses may differ in "
            "the last bits)",
            highlight=False,
        )

    # ---- the returns, by the rule
    out.print(pv.describe_rule(alpha, atol), highlight=False)
    try:
        verdict = pv.judge_returns(recorded["returns"], retrained["returns"], alpha, atol)
    except ValueError as exc:
        out.print(f"verdict: [red]disagrees[/]: {exc}", highlight=False)
        raise typer.Exit(1) from None
    table = Table(title=f"{cell_id}: {verdict.n} evaluation episodes")
    for col in ("returns", "mean ± std / value"):
        table.add_column(col)
    table.add_row("recorded", f"{verdict.recorded_mean:.5f} ± {verdict.recorded_std:.5f}")
    table.add_row("retrained", f"{verdict.retrained_mean:.5f} ± {verdict.retrained_std:.5f}")
    table.add_row("mean paired difference", f"{verdict.mean_difference:+.3g}")
    table.add_row("p-value (paired t-test)", f"{verdict.p_value:.3g}")
    out.print(table)
    losses_must_match = losses is not None and same_setting
    agrees = verdict.agrees and not losses_must_match
    if verdict.identical:
        why = "every episode's return is identical to the recorded one"
    elif verdict.agrees:
        why = (
            f"|mean paired difference| {abs(verdict.mean_difference):.3g} <= {atol:g}"
            if abs(verdict.mean_difference) <= atol
            else f"p = {verdict.p_value:.3g} >= {alpha:g}: not told from noise"
        )
    else:
        why = (
            f"|mean paired difference| {abs(verdict.mean_difference):.3g} > {atol:g} and "
            f"p = {verdict.p_value:.3g} < {alpha:g}"
        )
    if verdict.agrees and losses_must_match:
        why += "; but the losses differ on the same CPU, precision and seed, where they must not"
    if verdict.low_power:
        why += f" (only {verdict.n} episodes: the test catches shifts, not noisy differences)"
    label = "[green]agrees[/]" if agrees else "[red]disagrees[/]"
    out.print(f"verdict: {cell_id} {label} with its result: {why}", highlight=False)
    if not agrees:
        raise typer.Exit(1)
