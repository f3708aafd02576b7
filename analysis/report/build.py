"""The reproduction report: ``REPORT.md`` and its figures, from result files alone.

``ctrlbox report`` reads the experiment file (which cells exist), the grid's result files, the
datasets' statistics, the optional probe, latency and rig files, and the paper's values
(``analysis/paper_values.toml``) (:mod:`~ctrlbox.analysis.report.inputs`), and writes
``OUT/REPORT.md`` and ``OUT/figures/*.png`` in seconds. A cell without a result file is printed
as *missing*; nothing is estimated or filled in. The tables are in
:mod:`~ctrlbox.analysis.report.tables`; the conclusion, derived from the numbers by the rules
stated next to it, in :mod:`~ctrlbox.analysis.report.conclusion`.
"""

from __future__ import annotations

import time
from pathlib import Path

from ctrlbox.analysis.report import figures
from ctrlbox.analysis.report.claims import answer_section, claims_table
from ctrlbox.analysis.report.conclusion import FAILS, HOLDS, budget_phrase, conclusion
from ctrlbox.analysis.report.inputs import LATENCY_FILE, Inputs, read_inputs
from ctrlbox.analysis.report.tables import (
    budget_groups,
    budget_table,
    dataset_table,
    labels_table,
    noise_data,
    noise_table,
    paper_table,
    precision_table,
    rig_table,
    streaming_table,
    table_groups,
    timestep_table,
    tq_note,
)
from ctrlbox.analysis.results_table import (
    BF16_MARK,
    DIRTY_MARK,
    MISSING,
    MODEL_NAMES,
    TASK_NAMES,
    action_noise,
    group_cells,
    is_dirty,
)
from ctrlbox.learned.train import DEFAULT_PRECISION

__all__ = ["FAILS", "HOLDS", "Inputs", "build_report", "make_figures", "read_inputs"]


# ---------------------------------------------------------------------- figures


def make_figures(inp: Inputs, out: Path) -> dict[str, Path | None]:
    fig_dir = out / "figures"
    exp = inp.experiment
    made: dict[str, Path | None] = {}

    curves: dict[str, dict[str, list]] = {}
    for (dataset, model, options, compat), g in table_groups(inp, "expert").items():
        if compat != "paper" or options:
            continue
        title = f"{TASK_NAMES.get(exp.datasets[dataset].task)} ({dataset})"
        curves.setdefault(title, {}).setdefault(model, []).extend(
            r["learning_curve"] for r in g.results.values()
        )
    made["learning_curves"] = figures.learning_curves(curves, fig_dir / "learning_curves.png")

    budgets: dict[str, dict[str, dict[str, list]]] = {}
    for name, (dataset, model, _, _), g_here, g_long in budget_groups(inp):
        title = f"{TASK_NAMES.get(exp.datasets[dataset].task)} ({dataset})"
        for budget, g in ((inp.budget, g_here), (name, g_long)):
            budgets.setdefault(title, {}).setdefault(budget, {}).setdefault(model, []).extend(
                r["learning_curve"] for _, r in sorted(g.results.items())
            )
    made["budget_curves"] = figures.budget_curves(budgets, fig_dir / "budget_curves.png")

    sigmas, paper, release, _ = noise_data(inp)
    made["noise_sweep"] = figures.noise_sweep(
        sigmas, paper, release, 6.0, fig_dir / "noise_sweep.png"
    )

    loss: dict[str, dict[str, list]] = {}
    timestep_keys = list(dict.fromkeys(c.dataset for c in exp.cells if c.table == "timestep"))
    for c in exp.cells:
        if c.dataset not in timestep_keys or c.compat != "paper" or c.model not in ("dt", "dlstm"):
            continue
        res = inp.results.get(c.id)
        if res is None:
            continue
        trace = [v for row in res["learning_curve"] for v in row.get("loss_blocks", [])]
        if not trace:  # an older result: one point an epoch
            trace = [row["loss"] for row in res["learning_curve"]]
        init = dict(c.model_options).get("timestep_init", "N(0,1)")
        label = "DLSTM" if c.model == "dlstm" else f"DT, timestep {init}"
        title = f"σ = {action_noise(exp, c.dataset):g} V ({c.dataset})"
        loss.setdefault(title, {}).setdefault(label, []).append(trace)
    made["loss_curves"] = figures.loss_curves(loss, 100, fig_dir / "loss_curves.png")

    seeds: dict[str, dict[str, list[float]]] = {}
    for (dataset, model, options, compat), g in group_cells(
        [c for c in exp.cells if c.dataset in timestep_keys and c.model in ("dt", "dlstm")],
        inp.results,
    ).items():
        if compat != "paper":
            continue
        init = dict(options).get("timestep_init", "N(0, 1)")
        label = "DLSTM" if model == "dlstm" else f"DT, timestep {init}"
        title = f"σ = {action_noise(exp, dataset):g} V ({dataset})"
        seeds.setdefault(title, {})[label] = g.means
    made["timestep_seeds"] = figures.seed_dots(
        seeds, 6.0, "DT's timestep embedding against DLSTM", fig_dir / "timestep_seeds.png"
    )

    phase: dict[str, dict[str, list]] = {}
    _, _, _, by_sigma = noise_data(inp)
    for sigma, key in sorted(by_sigma.items()):
        panels = {}
        for model in MODEL_NAMES:  # every model, a panel saying so where its probe is missing
            probe = inp.probes.get(f"{key}.{model}.paper.s0") or {}
            panels[f"{MODEL_NAMES[model]} (seed 0)"] = probe.get("phase") or []
        if any(panels.values()) and key in inp.datasets:
            panels["expert (its data)"] = inp.datasets[key].get("phase", [])
        if any(panels.values()):
            phase[f"σ = {sigma:g} V"] = panels
    made["phase_portraits"] = figures.phase_portraits(phase, fig_dir / "phase_portraits.png")

    rtg: dict[str, dict[str, list[list]]] = {}
    data_return: dict[str, float] = {}
    for probe in inp.probes.values():
        if not probe.get("rtg"):
            continue
        cell = probe["cell"]
        if cell.get("model_options") or cell.get("batch_size"):
            continue  # the paper's recipe only
        title = f"{TASK_NAMES.get(cell['task'], cell['task'])} ({cell['dataset']})"
        rtg.setdefault(title, {}).setdefault(cell["model"], []).append(
            [(p["target_return"], p["mean"]) for p in probe["rtg"]]
        )
        if cell["dataset"] in inp.datasets:
            data_return[title] = inp.datasets[cell["dataset"]]["return_mean"]
    made["rtg_influence"] = figures.rtg_influence(rtg, data_return, fig_dir / "rtg_influence.png")
    made["inference_time"] = figures.inference_time(inp.latency, fig_dir / "inference_time.png")
    return made


# ---------------------------------------------------------------------- the document


def _figure(made: dict[str, Path | None], name: str, out: Path, caption: str, missing: str) -> str:
    path = made.get(name)
    if path is None:
        return f"_Figure {name}: {MISSING} — {missing}_"
    return f"![{caption}]({path.relative_to(out).as_posix()})\n\n_{caption}_"


def _damaged_section(inp: Inputs) -> list[str]:
    """The files that are there but could not be used (none: no section)."""
    if not inp.damaged:
        return []
    lines = [
        "## Damaged input files",
        "",
        f"{len(inp.damaged)} files could not be used and are left out of everything below (a "
        "cell whose result file is damaged reads *missing*); restore them, or delete them and "
        "make them again:",
        "",
    ]
    lines += [f"- `{path}`: {reason}" for path, reason in sorted(inp.damaged.items())]
    return [*lines, ""]


def _latency_missing(inp: Inputs) -> str:
    path = inp.results_dir / LATENCY_FILE
    if path in inp.damaged:
        return f"`{path}` is damaged ({inp.damaged[path]}): write it again with `make bench-save`"
    return f"no `{path}` yet (`make bench-save`)"


def _provenance_section(inp: Inputs) -> list[str]:
    """The code every result was made from, in full (a ``+dirty`` suffix kept), and the cells made
    from uncommitted code (``+dirty`` or ``allow_dirty: true``), marked DIRTY_MARK in the tables."""
    by_commit: dict[str, int] = {}
    for r in inp.results.values():
        commit = str(r["code"]["git_commit"])
        by_commit[commit] = by_commit.get(commit, 0) + 1
    dirty = sorted(cell_id for cell_id, r in inp.results.items() if is_dirty(r))
    lines = ["## Provenance", ""]
    if not by_commit:
        return [*lines, "No results yet.", ""]
    lines.append("Code of the results shown (full commit: cells):")
    lines.append("")
    lines += [f"- `{c}`: {n}" for c, n in sorted(by_commit.items())]
    lines.append("")
    if dirty:
        lines.append(
            f"{DIRTY_MARK.strip()} {len(dirty)} of {len(inp.results)} results were made from code "
            "with uncommitted changes (their commit ends in `+dirty`, or they record "
            "`allow_dirty: true`): what they ran is not exactly any commit. They are marked"
            f"{DIRTY_MARK} in the tables:"
        )
        lines.append("")
        lines.append(", ".join(f"`{c}`" for c in dirty))
    else:
        lines.append("Every result shown was made from committed code.")
    return [*lines, ""]


def _longer_budgets(exp, budget) -> str:
    """The experiment's budgets of more steps than ``budget``, each as the file defines it."""
    longer = [b for b in exp.budgets.values() if b.steps > budget.steps]
    return (
        "; ".join(
            f"`{b.name}`: {b.epochs} epochs of {b.steps_per_epoch:,} steps, warm-up "
            f"{b.warmup_steps:,}"
            for b in longer
        )
        or "no budget of the experiment file has more steps"
    )


def build_report(inp: Inputs, out: Path) -> Path:
    """Write ``OUT/REPORT.md`` and its figures; return the report's path."""
    from ctrlbox.atomic import write_bytes

    exp = inp.experiment
    budget = exp.budget(inp.budget)
    made = make_figures(inp, out)
    commits = sorted({str(r["code"]["git_commit"]) for r in inp.results.values()})
    n_dirty = sum(is_dirty(r) for r in inp.results.values())
    cpu_h = sum(r.get("train_cpu_seconds", 0.0) for r in inp.results.values()) / 3600
    seeds = sorted({c.seed for c in exp.cells})
    n_bf16 = sum(r.get("precision") == "bf16" for r in inp.results.values())
    precisions = (
        f"{len(inp.results) - n_bf16} cells in fp32, {n_bf16} in bf16 (`--precision bf16`, "
        f"marked{BF16_MARK} after their per-seed numbers; the default is {DEFAULT_PRECISION}, "
        "and a cell trained in both is shown in it; the bf16-against-fp32 table below is the "
        "evidence that the two give the same returns)"
    )
    paper_src = inp.paper.get("source", {})
    arxiv = f", arXiv {paper_src['arxiv']}" if paper_src.get("arxiv") else ""
    lines = [
        "# Reproduction: How Crucial is Transformer in Decision Transformer?",
        "",
        f"Siebenborn, Belousov, Huang, Peters (2022){arxiv}. "
        f"Built by `ctrlbox report` from {len(inp.results)} of {len(exp.cells)} cells' result "
        f"files in `{inp.results_dir}` (budget `{budget.name}`), "
        f"{time.strftime('%Y-%m-%d')}. Nothing here is estimated: a cell without a result "
        "file reads *missing*.",
        "",
        "## How the numbers were made",
        "",
        f"- Cells: `{exp.path.as_posix()}`; each trained by `ctrlbox grid run "
        f"{exp.path.as_posix()} --budget {budget.name}` (one CPU thread per cell, "
        f"{precisions}): {budget.epochs} epochs × {budget.steps_per_epoch} steps, "
        f"warm-up {budget.warmup_steps}, the paper's models and optimizer; then "
        f"{budget.eval_episodes} evaluation episodes (batched for correct models; one episode a "
        "forward pass for `release`, as the released code evaluated).",
        f"- Seeds {', '.join(map(str, seeds))}; per seed the mean ± std over the evaluation "
        "episodes, over seeds the mean with a 95 % Student-t interval.",
        f"- Training CPU time of the cells present: {cpu_h:.1f} h; code: "
        f"{len(commits)} commits (in full under Provenance below), {n_dirty} cells from "
        f"uncommitted code, marked{DIRTY_MARK}.",
        "- `compat = release` is the released code's two defects (DLSTM recurring across the "
        "batch; DT's actions capped at ±1 V); `paper` is the models as the paper describes them.",
        "- Paper values: `analysis/paper_values.toml` (with where each stands in the paper); "
        "— where the paper reports none.",
        "",
        *_damaged_section(inp),
        "## Datasets",
        "",
        dataset_table(inp),
        "",
        tq_note(inp),
        "",
        "## Expert data (the paper's expert table)",
        "",
        paper_table(inp, "expert"),
        "",
        _figure(
            made,
            "learning_curves",
            out,
            "Return per epoch, correct models, each seed a line.",
            "no expert cells yet",
        ),
        "",
        "## The budget: more training steps",
        "",
        f"Every other table of this report is at the `{budget.name}` budget. The cells below "
        f"were also trained for longer ({_longer_budgets(exp, budget)}), each evaluated after "
        f"every epoch; beside them the same cells at `{budget.name}`.",
        "",
        budget_table(inp),
        "",
        _figure(
            made,
            "budget_curves",
            out,
            f"Return per epoch at the longer budget (solid) and at `{budget.name}` (dashed), "
            "each seed a line; the step axis is logarithmic.",
            "no cell trained at a longer budget yet",
        ),
        "",
        "## Replay data (the paper's replay table)",
        "",
        paper_table(inp, "replay"),
        "",
        "## An optimal expert: the MPC's swing-up (not in the paper)",
        "",
        "The nonlinear MPC (`ctrlbox run -c mpc`: multiple shooting, a 1 s plan, one SQP step "
        "a tick) swings up and balances in one controller; its demonstrations are optimal, "
        "smooth and noise-free, the case where the sequence models failed on the LQR's "
        "stabilization data. Does DT or DLSTM learn this expert's swing-up?",
        "",
        paper_table(inp, "mpc"),
        "",
        "## The rig (emulated Furuta pendulum over the serial protocol, in real time)",
        "",
        "Each row runs its cell's checkpoint with `ctrlbox run --target hw` against `ctrlbox "
        "emulate` over a pseudo-terminal: MAVLink 2 at 250 Hz in wall-clock time, a fresh "
        "emulator an episode, the pendulum at rest with an offset drawn from N(0, 0.01) rad "
        "(the same draws for every seed, so seeds are paired). Real-time quality is beside the "
        "returns: deadlines the loop missed, states the link lost, and the host's load while "
        "the row ran.",
        "",
        rig_table(inp),
        "",
        "## Why DT fails on Furuta stabilization, measured",
        "",
        "### Action noise in the expert's data",
        "",
        noise_table(inp),
        "",
        _figure(
            made,
            "noise_sweep",
            out,
            "Return against the action noise σ of the LQR "
            "expert's data: dots are seeds, lines their mean, crosses the release "
            "models at seed 0.",
            "no noise-sweep cells yet",
        ),
        "",
        "### DT's timestep embedding",
        "",
        timestep_table(inp),
        "",
        _figure(
            made,
            "loss_curves",
            out,
            "Training loss (means over 100 steps) of DT's three "
            "timestep-embedding options and of DLSTM.",
            "no timestep cells yet",
        ),
        "",
        _figure(
            made,
            "timestep_seeds",
            out,
            "Return of DT with each timestep embedding and of DLSTM: a dot a seed, the bar "
            "their mean; the dotted line is the best possible return (6.0).",
            "no timestep cells yet",
        ),
        "",
        "### Clean labels on noisy states",
        "",
        labels_table(inp),
        "",
        "### Training in bf16 against fp32",
        "",
        "The same cells, trained under `torch.autocast(bfloat16)` (`--precision bf16`) and in "
        "fp32, on the same data and seed:",
        "",
        precision_table(inp),
        "",
        "### Phase portraits, return-to-go and inference time",
        "",
        _figure(
            made,
            "phase_portraits",
            out,
            "α–α̇ of five evaluation episodes of DT, DLSTM and BC (stabilize, seed 0; "
            "a row per σ of the expert's data) beside five episodes of that data; a panel "
            "says where a model has no probe yet. Lines break where α wraps at ±π.",
            "no probe files yet (`ctrlbox grid probe`)",
        ),
        "",
        _figure(
            made,
            "rtg_influence",
            out,
            "Evaluation return against the target return the "
            "policy is conditioned on; the dotted line is the data's mean return.",
            "no probe files yet (`ctrlbox grid probe`)",
        ),
        "",
        _figure(
            made,
            "inference_time",
            out,
            "Per-step inference through the controller adapter, batch 1, one thread: p50 and "
            f"p99, torch and ONNX Runtime ({inp.latency_meta.get('date', '?')}, "
            f"{inp.latency_meta.get('machine', '?')}: "
            f"`{inp.latency_meta.get('command', 'make bench-save')}`).",
            _latency_missing(inp),
        ),
        "",
        "## DLSTM in window and in streaming mode",
        "",
        "The paper's DLSTM reads a window of the last K = 20 steps, from zero state, every "
        "step. Streaming (`-o streaming=true`) carries the LSTM state from step to step and "
        "feeds one step: the same actions for the first K steps, a longer memory after. Both "
        "modes of the same checkpoint on the same 30 start states "
        "(`ctrlbox grid probe`, all episodes in one batch, one thread):",
        "",
        streaming_table(inp),
        "",
        "## Answer",
        "",
        "Does the transformer matter, does DT's timestep embedding, does the data, does the "
        f"budget: one answer an environment and one overall, {budget_phrase(inp)}, each by the "
        "rules of `analysis/report/claims.py` (per seed: a seed holds at ≥ "
        f"{HOLDS}, falls below {FAILS}; two models compared over seeds by Welch's t-test, "
        "*not significant* where p ≥ 0.05; effects paired seed against seed):",
        "",
        *[f"- {s}" for s in answer_section(inp)],
        "",
        "## The paper's claims",
        "",
        f"Each verdict by a stated rule over the cells present, {budget_phrase(inp)} (not the "
        "paper's budget): *reproduced*, *not reproduced*, *reproduced only under stated "
        "conditions*, or *not measured*.",
        "",
        claims_table(inp),
        "",
        "## Conclusion",
        "",
        *[f"- {s}" for s in conclusion(inp)],
        "",
        *_provenance_section(inp),
    ]
    text = "\n".join(lines)
    return write_bytes(out / "REPORT.md", text.encode())
