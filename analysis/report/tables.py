"""The report's tables, as Markdown, from :class:`~ctrlbox.analysis.report.inputs.Inputs`.

Each table prints *missing* for a cell without a result file; nothing is estimated.
"""

from __future__ import annotations

import numpy as np

from ctrlbox.analysis.report.inputs import Inputs
from ctrlbox.analysis.results_table import (
    DIRTY_MARK,
    MISSING,
    MODEL_NAMES,
    PAPER_ENV,
    TASK_NAMES,
    Group,
    action_noise,
    group_cells,
    is_dirty,
    mean_ci,
    paper_dataset,
    paper_entry,
    paper_value,
)


def md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def table_groups(inp: Inputs, table: str) -> dict[tuple, Group]:
    cells = [c for c in inp.experiment.cells if c.table == table]
    return group_cells(cells, inp.results)


def paper_table(inp: Inputs, table: str) -> str:
    """The paper's expert or replay table: a row per (environment, model, compat)."""
    groups = table_groups(inp, table)
    if not groups:
        return "_No cells of this table in the experiment file._"
    seeds = sorted({s for g in groups.values() for s in g.seeds})
    header = ["environment", "data", "data's return", "paper's data", "model", "compat", "paper"]
    header += [f"seed {s}" for s in seeds] + ["over seeds: mean [95 % CI]", "CPU min/cell"]
    rows = []
    for (dataset, model, options, compat), g in groups.items():
        spec = inp.experiment.datasets[dataset]
        label = MODEL_NAMES[model] + "".join(f" {k}={v}" for k, v in options)
        paper = paper_value(inp.paper, table, spec.task, model) if compat == "paper" else ""
        stats = inp.datasets.get(dataset)
        data_return = f"{stats['return_mean']:.3f}" if stats else MISSING
        paper_data = paper_value(inp.paper, table, spec.task, "data") if compat == "paper" else ""
        row = [TASK_NAMES.get(spec.task, spec.task), f"`{dataset}`", data_return, paper_data]
        row += [label, compat]
        row.append(paper)
        row += [g.per_seed(s) if s in g.seeds else "" for s in seeds]
        row += [g.over_seeds(), g.cpu_minutes()]
        rows.append(row)
    return md_table(header, rows)


def noise_data(inp: Inputs) -> tuple[list[float], dict, dict, dict[float, str]]:
    """σ values, per-model seed means (paper compat), release seed-0 means, dataset per σ."""
    exp = inp.experiment
    by_sigma: dict[float, str] = {}
    for key, spec in exp.datasets.items():
        labels = spec.options.get("action_labels", "applied")
        if spec.task == "stabilize" and spec.behavior == "lqr" and labels == "applied":
            by_sigma.setdefault(action_noise(exp, key), key)
    sigmas = sorted(by_sigma)
    cells = [c for c in exp.cells if c.dataset in by_sigma.values() and not c.model_options]
    groups = group_cells(cells, inp.results)
    paper = {m: [] for m in MODEL_NAMES}
    release: dict[str, list[float | None]] = {m: [] for m in MODEL_NAMES}
    for sigma in sigmas:
        key = by_sigma[sigma]
        for model in MODEL_NAMES:
            g = groups.get((key, model, (), "paper"))
            paper[model].append(g.means if g else [])
            r = groups.get((key, model, (), "release"))
            release[model].append(r.results[0]["mean"] if r and 0 in r.results else None)
    return sigmas, paper, release, by_sigma


def noise_table(inp: Inputs) -> str:
    sigmas, _, release, by_sigma = noise_data(inp)
    if not sigmas:
        return "_No noise sweep in the experiment file._"
    header = ["σ (V)", "dataset"]
    header += [f"{MODEL_NAMES[m]} [95 % CI]" for m in MODEL_NAMES]
    header += [f"{MODEL_NAMES[m]} release s0" for m in MODEL_NAMES]
    header += ["occupied cells", "step change / RMS"]
    rows = []
    groups = group_cells(
        [c for c in inp.experiment.cells if c.dataset in by_sigma.values()], inp.results
    )
    for i, sigma in enumerate(sigmas):
        key = by_sigma[sigma]
        row = [f"{sigma:g}", f"`{key}`"]
        for model in MODEL_NAMES:
            g = groups.get((key, model, (), "paper"))
            row.append(g.over_seeds() if g else "—")
        for model in MODEL_NAMES:
            v = release[model][i]
            has_cell = (key, model, (), "release") in groups
            row.append(f"{v:.3f}" if v is not None else (MISSING if has_cell else "—"))
        stats = inp.datasets.get(key, {})
        row.append(str(stats.get("occupied_cells", MISSING)))
        ratio = stats.get("step_change_ratio")
        row.append(f"{ratio:.2f}" if ratio is not None else MISSING)
        rows.append(row)
    return md_table(header, rows)


def timestep_table(inp: Inputs) -> str:
    exp = inp.experiment
    keys = list(dict.fromkeys(c.dataset for c in exp.cells if c.table == "timestep"))
    if not keys:
        return "_No timestep cells in the experiment file._"
    cells = [c for c in exp.cells if c.dataset in keys and c.model in ("dt", "dlstm")]
    groups = group_cells([c for c in cells if c.compat == "paper"], inp.results)
    header = ["dataset", "σ (V)", "model", "return [95 % CI]", "final training loss (seeds)"]
    rows = []
    for (dataset, model, options, _), g in groups.items():
        init = dict(options).get("timestep_init", "N(0, 1)" if model == "dt" else "—")
        label = MODEL_NAMES[model] + (f", timestep {init}" if model == "dt" else "")
        losses = ", ".join(f"{v:.4f}" for v in g.final_losses()) or MISSING
        sigma = f"{action_noise(exp, dataset):g}"
        rows.append([f"`{dataset}`", sigma, label, g.over_seeds(), losses])
    return md_table(header, rows)


def labels_table(inp: Inputs) -> str:
    groups = table_groups(inp, "labels")
    if not groups:
        return "_No intended-label cells in the experiment file._"
    rows = []
    noisy = None
    for key, spec in inp.experiment.datasets.items():
        applied = spec.options.get("action_labels", "applied") == "applied"
        if applied and spec.task == "stabilize" and action_noise(inp.experiment, key) == 0.5:
            noisy = key
    noisy_groups = group_cells(
        [c for c in inp.experiment.cells if c.dataset == noisy and c.compat == "paper"],
        inp.results,
    )
    for (_, model, options, compat), g in groups.items():
        other = noisy_groups.get((noisy, model, options, compat))
        rows.append([MODEL_NAMES[model], g.over_seeds(), other.over_seeds() if other else "—"])
    return md_table(
        ["model", "0.5 V run, intended labels", "0.5 V run, applied (noisy) labels"], rows
    )


def dataset_table(inp: Inputs) -> str:
    rows = []
    for key, spec in inp.experiment.datasets.items():
        s = inp.datasets.get(key)
        paper = paper_dataset(inp.paper, spec.task, spec.quality, spec.options)
        paper_cells = [str(paper["trajectories"]), f"{paper['tq']:.2f}"] if paper else ["—", "—"]
        if s is None:
            rows.append([f"`{key}`", spec.id, spec.behavior, MISSING, "", "", *paper_cells])
            rows[-1] += ["", "", "", ""]
            continue
        std = ", ".join(f"{v:.3f}" for v in s["state_std"])
        rows.append(
            [
                f"`{key}`",
                spec.id,
                f"{spec.behavior} {spec.quality}",
                str(s["episodes"]),
                f"{s['return_mean']:.3f} ± {s['return_std']:.3f}",
                _tq(s, spec.task),
                *paper_cells,
                std,
                str(s.get("occupied_cells", "—")),
                f"{s['step_change_ratio']:.2f}",
                f"{100 * s['fraction_beyond_1V']:.1f} %",
            ]
        )
    header = [
        "key",
        "dataset id",
        "behaviour",
        "episodes",
        "return",
        "TQ",
        "paper's trajectories",
        "paper's TQ",
        "state std (θ, α, θ̇, α̇)",
        "occupied cells",
        "step change / RMS",
        "share of \\|u\\| > 1 V",
    ]
    return md_table(header, rows)


def _tq(stats: dict, task: str) -> str:
    """TQ as the paper's numbers are made (:meth:`ctrlbox.tasks.Task.trajectory_quality`: 0 at the
    random policy's return, 1 at the task's most); "—" for a task not installed here."""
    from ctrlbox.tasks import get_task

    try:
        spec = get_task(task)
    except ValueError:
        return "—"
    return f"{spec.trajectory_quality(stats['return_mean']):.2f}"


def budget_groups(inp: Inputs) -> list[tuple[str, tuple, Group, Group]]:
    """(budget, key, this budget's group, that budget's group) for every group of cells with a
    result at a budget of more steps than the report's (``inp.other_budgets``)."""
    out = []
    here = group_cells(inp.experiment.cells, inp.results)
    for name, results in inp.other_budgets.items():
        longer = group_cells(inp.experiment.cells, results)
        for key, g in longer.items():
            if g.results:
                out.append((name, key, here[key], g))
    return out


def budget_table(inp: Inputs) -> str:
    """The cells trained at a longer budget beside the same cells at the report's: per seed the
    final return, over seeds the mean, and each seed's best epoch at either budget."""
    found = budget_groups(inp)
    if not found:
        return f"_No cell has a result at a budget of more steps than `{inp.budget}` yet._"
    seeds = sorted({s for *_, g_long in found for s in g_long.seeds})
    rows = []
    for name, (dataset, model, options, compat), g_here, g_long in found:
        label = MODEL_NAMES[model] + "".join(f" {k}={v}" for k, v in options)
        for budget, g in ((inp.budget, g_here), (name, g_long)):
            best = [
                max(r["learning_curve"], key=lambda row: row["return_mean"])
                for _, r in sorted(g.results.items())
                if r.get("learning_curve")
            ]
            rows.append(
                [
                    f"`{dataset}`",
                    label,
                    compat,
                    f"`{budget}` ({inp.experiment.budget(budget).steps:,} steps)",
                    *(g.per_seed(s) for s in seeds),
                    g.over_seeds(),
                    ", ".join(f"{b['return_mean']:.3f} (step {b['step']:,})" for b in best) or "—",
                ]
            )
    header = ["data", "model", "compat", "budget", *(f"seed {s}" for s in seeds)]
    return md_table([*header, "over seeds: mean [95 % CI]", "best epoch (return, step)"], rows)


def tq_note(inp: Inputs) -> str:
    """How the TQ column is made, the random policy's return of each task, and whether the
    paper's printed TQs follow from its own data returns the same way."""
    from ctrlbox.tasks import get_task

    tasks = list(dict.fromkeys(spec.task for spec in inp.experiment.datasets.values()))
    floors = ", ".join(
        f"{t.name} {t.random_return:g} (most {t.max_return:g})" for t in map(get_task, tasks)
    )
    checks, agree, ratio, most = [], 0, "", 3.0
    for row in inp.paper.get("dataset", []):
        task = next((t for t, env in PAPER_ENV.items() if env == row.get("env")), None)
        data = None if task is None else paper_entry(inp.paper, row.get("kind"), task, "data")
        if data is None or "tq" not in row:
            continue
        ours = get_task(task).trajectory_quality(data["mean"])
        agree += round(ours, 2) == round(row["tq"], 2)
        if data.get("std") and row["tq"] > 0 and data["mean"] > 0:
            best = data["mean"] / row["tq"]  # the best episode a mean-over-best TQ would need
            sds = (best - data["mean"]) / data["std"]
            if sds > most:  # the dataset where that reading is least plausible
                most = sds
                ratio = (
                    f" A ratio to a dataset's best episode could not give its "
                    f"{TASK_NAMES.get(task, task)} {row['kind']} TQ of {row['tq']:.2f} from "
                    f"{data['mean']:g} ± {data['std']:g}: the best episode would be "
                    f"{best:.2f}, {sds:.1f} standard deviations above the mean."
                )
        checks.append(f"{TASK_NAMES.get(task, task)} {row['kind']} {data['mean']:g} → {ours:.2f} "
                      f"(printed {row['tq']:.2f})")  # fmt: skip
    text = (
        "TQ (trajectory quality, Schweighofer et al. 2021): where a dataset's mean return stands "
        "between the uniformly random policy's return on its task (0) and the most an episode "
        "of the task can return (1). The random policy's mean returns, 100 episodes "
        f"(`ctrlbox eval -c random --task TASK --episodes 100`): {floors}."
    )
    if checks:
        text += (
            " The paper calls TQ the mean return relative to the best; its own data returns, "
            f"made into TQ this way, give the TQ it prints for {agree} of its {len(checks)} "
            f"datasets: {'; '.join(checks)}.{ratio}"
        )
    return text


def _ratio(a: float, b: float) -> str:
    return f"({a / b:.2f}x)" if b > 0 else "(—)"  # an old result without its CPU time: 0


def precision_table(inp: Inputs) -> str:
    """The cells trained in both fp32 and bf16: returns, final loss, training CPU time; how many
    were trained in bf16 only (their returns are in the tables above)."""
    rows = []
    only_bf16 = 0
    for cell_id, b in inp.bf16.items():
        a = inp.fp32.get(cell_id)
        if a is None:
            only_bf16 += 1
            continue
        mark = DIRTY_MARK if is_dirty(a) or is_dirty(b) else ""
        rows.append(
            [
                f"`{cell_id}`{mark}",
                f"{a['mean']:.4f} ± {a['std']:.4f}",
                f"{b['mean']:.4f} ± {b['std']:.4f}",
                f"{a['learning_curve'][-1]['loss']:.5f} / {b['learning_curve'][-1]['loss']:.5f}",
                f"{a['train_cpu_seconds']:.0f} / {b['train_cpu_seconds']:.0f} s "
                + _ratio(a["train_cpu_seconds"], b["train_cpu_seconds"]),
            ]
        )
    if not rows:
        if only_bf16:
            return f"_No cell has been trained in both precisions; {only_bf16} in bf16 only._"
        return "_No cell has been trained in bf16 yet (`ctrlbox grid run ... --precision bf16`)._"
    header = ["cell", "fp32 return", "bf16 return", "final loss fp32 / bf16", "CPU fp32 / bf16"]
    table = md_table(header, rows)
    if only_bf16:
        table += f"\n\n{only_bf16} further cells were trained in bf16 only (tables above, marked)."
    return table


def rig_seed(result: dict) -> int:
    """The cell seed of a rig result (files from before seeds were written carry it in the id)."""
    if "seed" in result:
        return int(result["seed"])
    tail = result.get("cell", "").rsplit(".s", 1)[-1]
    return int(tail) if tail.isdigit() else 0


def rig_table(inp: Inputs) -> str:
    """The experiment's rig rows, each seed of a row's cell a column entry; missing where no result
    file exists. Real-time quality beside the returns: the loop's deadline misses and the states
    the link lost, summed over the row's episodes."""
    from ctrlbox.analysis.experiment import row_seeds
    from ctrlbox.analysis.records import shown_path

    rows_of = inp.experiment.rig
    if not rows_of:
        return "_The experiment file has no `[[rig]]` rows._"
    found = {(r["row"], rig_seed(r)): r for r in inp.rig}
    rows = []
    for row in sorted(rows_of, key=lambda r: r["order"]):
        per_seed, means, misses, lost, episodes, command = [], [], 0, 0, set(), None
        loads = []
        seeds = row_seeds(row)
        for s in seeds:
            r = found.get((row["row"], s))
            if r is None:
                per_seed.append(f"s{s}: {MISSING}")
                continue
            per_seed.append(f"s{s}: {r['mean']:.3f} ± {r['std']:.3f}")
            means.append(r["mean"])
            misses += sum(r.get("deadline_misses", []))
            lost += sum(r.get("missed_states", []))
            episodes.add(r.get("episodes", len(r.get("returns", []))))
            load = r.get("load_average")
            loads.append(f"s{s}: {np.mean(load):.1f}" if load else f"s{s}: —")
            command = command or r.get("command")
        if means:
            mean, lo, hi = mean_ci(means)
            over = f"{mean:.3f}" if len(means) == 1 else f"{mean:.3f} [{lo:.3f}, {hi:.3f}]"
            if len(means) < len(seeds):
                over += f" ({len(means)} of {len(seeds)} seeds)"
        else:
            over = MISSING
        rows.append(
            [
                row["row"],
                row.get("paper", "—"),
                "; ".join(per_seed),
                over,
                ", ".join(str(e) for e in sorted(episodes)) or "—",
                f"{misses} / {lost}" if means else "—",
                "; ".join(loads) or "—",
                f"`{command or 'ctrlbox grid rig ' + shown_path(inp.experiment.path)}`",
            ]
        )
    header = ["row", "paper", "per seed (mean ± std)", "over seeds [95 % CI]", "episodes a seed"]
    header += ["deadline misses / lost states", "host load (1-min average)", "command"]
    return md_table(header, rows)


def streaming_table(inp: Inputs) -> str:
    """DLSTM cells probed in window and streaming mode on the same episodes (``grid probe``)."""
    rows = []
    for cell_id, probe in sorted(inp.probes.items()):
        pair = probe.get("streaming")
        if not pair:
            continue
        w, s = pair["window"], pair["streaming"]
        cell = probe["cell"]
        worst = max(abs(a - b) for a, b in zip(w["returns"], s["returns"], strict=True))
        rows.append(
            [
                f"`{cell_id}`",
                TASK_NAMES.get(cell["task"], cell["task"]),
                str(cell["seed"]),
                f"{w['mean']:.3f} ± {w['std']:.3f}",
                f"{s['mean']:.3f} ± {s['std']:.3f}",
                f"{worst:.3f}",
                f"{w['wall_seconds']:.1f} / {s['wall_seconds']:.1f}",
            ]
        )
    if not rows:
        return (
            f"{MISSING}: no DLSTM cell probed yet (`ctrlbox grid probe FILE --only dlstm "
            "--seed 0 --seed 1 --seed 2`)."
        )
    header = [
        "cell",
        "task",
        "seed",
        "window (K = 20)",
        "streaming",
        "largest episode difference",
        "eval wall s, window / streaming",
    ]
    return md_table(header, rows)
