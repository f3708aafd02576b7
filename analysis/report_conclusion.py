"""The report's conclusion: statements derived from the numbers by stated rules, and what they
cannot decide."""

from __future__ import annotations

import numpy as np

from ctrlbox.analysis.report_inputs import Inputs
from ctrlbox.analysis.report_tables import _groups, noise_data
from ctrlbox.analysis.results_table import (
    MODEL_NAMES,
    TASK_NAMES,
    Group,
    action_noise,
    group_cells,
    paper_number,
    paper_value,
)

HOLDS = 5.5  # a stabilization return that holds the pendulum upright (of 6.0)
FAILS = 3.0  # below this a stabilization run has fallen in most episodes


def _mean(g: Group | None) -> float | None:
    return float(np.mean(g.means)) if g is not None and g.means else None


def _seeds_at_zero(groups: dict, key0: str) -> list[str]:
    """How many seeds of DT and DLSTM hold on the noise-free data: a mean over three seeds between
    the two rules says less than the seeds themselves."""
    held, text = {}, []
    for model in ("dt", "dlstm"):
        g = groups.get((key0, model, (), "paper"))
        if g is None or not g.means:
            return []
        held[model] = (sum(m >= HOLDS for m in g.means), len(g.means), g.means)
        n_held, n, means = held[model]
        text.append(
            f"{MODEL_NAMES[model]} in {n_held} of {n} ({', '.join(f'{m:.3f}' for m in means)})"
        )
    out = [f"Per seed at σ = 0 (rule: a seed holds at ≥ {HOLDS}): " + "; ".join(text) + "."]
    (dt_held, _, dt_means), (dl_held, _, dl_means) = held["dt"], held["dlstm"]
    if dt_held == 0 and max(dt_means) < FAILS and dl_held > 0:
        out.append(
            f"DT falls on every seed (best {max(dt_means):.3f}) where DLSTM holds on "
            f"{dl_held}: on the noise-free data, at this budget, the direction of the paper's "
            f"result holds. Its size does not: DLSTM's seeds spread from {min(dl_means):.3f} to "
            f"{max(dl_means):.3f}: whether DLSTM holds on these data is a matter of the seed."
        )
    return out


def _cap_statements(inp: Inputs, sigmas, paper, release, key0: str) -> list[str]:
    """How much the released DT's ±1 V cap moves its return, against the paper's DT gap."""
    beyond = inp.datasets.get(key0, {}).get("fraction_beyond_1V")
    if beyond is None:
        return []
    text = (
        f"The ±1 V cap of the released DT: the noise-free expert commands beyond ±1 V in "
        f"{100 * beyond:.1f} % of its steps"
    )
    points = [
        (s, release["dt"][i], float(np.mean(paper["dt"][i])))
        for i, s in enumerate(sigmas)
        if release["dt"][i] is not None and paper["dt"][i]
    ]
    if points:
        text += "; DT with the cap against without: " + ", ".join(
            f"σ = {s:g}: {r:.3f} vs {p:.3f}" for s, r, p in points
        )
    zero = [(r, p) for s, r, p in points if s == 0.0]
    if zero:
        capped, free = zero[0]
        p_dt = paper_number(inp.paper, "expert", "stabilize", "dt")
        p_dlstm = paper_number(inp.paper, "expert", "stabilize", "dlstm")
        if p_dt is not None and p_dlstm is not None and p_dlstm > p_dt:
            gap = p_dlstm - p_dt
            text += (
                f". At σ = 0 the cap moves DT's return by {capped - free:+.3f}, "
                f"{abs(capped - free) / gap:.0%} of the paper's DLSTM-DT gap "
                f"({p_dlstm:.2f} - {p_dt:.2f} = {gap:.2f})"
            )
        if free < FAILS:
            text += (
                f". Without the cap DT falls as well ({free:.3f}; rule: under {FAILS}): the cap "
                "alone does not explain DT's failure"
            )
        elif capped < FAILS:
            text += f". Without the cap DT holds ({free:.3f}): the cap explains its failure"
    return [text + "."]


def _timestep_statements(inp: Inputs) -> tuple[list[str], list[str]]:
    """Whether another timestep embedding of DT changes whether it holds: statements, open
    points. Rule: an option decides where DT with it holds (≥ HOLDS) and with N(0, 1) falls
    (< FAILS), or the other way round."""
    options = _groups(inp, "timestep")
    if not options:
        return [], []
    datasets = list(dict.fromkeys(key[0] for key in options))
    base = group_cells(
        [
            c
            for c in inp.experiment.cells
            if c.dataset in datasets and c.model == "dt" and not c.model_options
        ],
        inp.results,
    )
    out, missing = [], []
    for dataset in datasets:
        b = base.get((dataset, "dt", (), "paper"))
        present = [
            (dict(o).get("timestep_init"), g)
            for (d, m, o, c), g in options.items()
            if d == dataset and c == "paper" and g.means
        ]
        absent = [
            str(dict(o).get("timestep_init"))
            for (d, m, o, c), g in options.items()
            if d == dataset and c == "paper" and len(g.means) < len(g.cells)
        ]
        if absent:
            missing.append(f"`{dataset}`: timestep {', '.join(absent)}")
        if b is None or not b.means or not present:
            continue
        b_mean = float(np.mean(b.means))
        sigma = action_noise(inp.experiment, dataset)
        parts = [f"N(0, 1) {b_mean:.3f} over {len(b.means)} seed(s)"] + [
            f"{init} {float(np.mean(g.means)):.3f} over {len(g.means)}" for init, g in present
        ]
        deciding = [
            str(init)
            for init, g in present
            if (float(np.mean(g.means)) >= HOLDS and b_mean < FAILS)
            or (float(np.mean(g.means)) < FAILS and b_mean >= HOLDS)
        ]
        verdict = (
            f"the timestep embedding decides whether DT holds here ({', '.join(deciding)})"
            if deciding
            else "no option of the embedding changes whether DT holds"
        )
        out.append(
            f"DT's timestep embedding at σ = {sigma:g} V: " + ", ".join(parts) + f": {verdict}."
        )
    open_points = (
        ["The timestep-embedding cells are incomplete (" + "; ".join(missing) + ")."]
        if missing
        else []
    )
    return out, open_points


def _answer(inp, sigmas, paper, by_sigma, split, cap_ruled_out, fitted) -> list[str]:
    """The paper's question answered from the statements' rules, where they allow it: is the
    transformer crucial? No, where DT never holds on data DLSTM falls on and DLSTM holds on some
    data DT falls on; then what is ruled out as DT's cause and what its failure goes with."""
    means = {m: [float(np.mean(v)) if v else None for v in paper[m]] for m in ("dt", "dlstm")}
    dt_beats = [
        s
        for s, d, lstm in zip(sigmas, means["dt"], means["dlstm"], strict=True)
        if d is not None and lstm is not None and d >= HOLDS and lstm < FAILS
    ]
    if not split or dt_beats:
        return []
    text = (
        "**Answer, by these numbers:** the transformer is not crucial for Furuta stabilization "
        "from offline data, and here it is the weaker sequence model: at no σ does DT hold where "
        "DLSTM falls, and at σ = " + ", ".join(f"{s:g}" for s, *_ in split) + " V DLSTM holds "
        "where DT falls."
    )
    ruled = (["the ±1 V cap"] if cap_ruled_out else []) + (
        ["a failure to fit the data"] if fitted else []
    )
    if ruled:
        text += " Ruled out as DT's cause: " + " and ".join(ruled) + "."
    holds = {
        m: next((i for i, v in enumerate(means[m]) if v is not None and v >= HOLDS), None)
        for m in ("dt", "dlstm")
    }
    stats = [inp.datasets.get(by_sigma[s], {}) for s in sigmas]
    cells = [st.get("occupied_cells") for st in stats]
    change = [st.get("step_change_ratio") for st in stats]
    i, j = holds["dt"], holds["dlstm"]
    if i is not None and j is not None and None not in cells and None not in change:
        text += (
            f" What changes along the sweep: the states' coverage grows slowly ({cells[0]} "
            f"occupied cells at σ = 0, {cells[j]} at {sigmas[j]:g} V, {cells[-1]} at "
            f"{sigmas[-1]:g} V), the command's step-to-step change fast ({change[0]:.2f}, "
            f"{change[j]:.2f}, {change[-1]:.2f} of its RMS). DLSTM holds from σ = {sigmas[j]:g} V, "
            f"DT from {sigmas[i]:g} V."
        )
        if j < i and cells[j] < 1.1 * cells[0]:
            text += (
                f" Where DLSTM starts to hold the coverage has grown by "
                f"{cells[j] / cells[0] - 1:.0%} and the command's predictability has gone: "
                "DLSTM's failure on the noise-free data goes with a predictable command, not "
                "only with narrow states. Which of the two DT lacks, the sweep alone cannot "
                "separate: the intended-label cells (wide states, predictable labels) can."
            )
    return [text]


def conclusion(inp: Inputs) -> list[str]:
    """Statements the numbers support, each with the rule that made it; and what is open."""
    exp = inp.experiment
    sigmas, paper, release, by_sigma = noise_data(inp)
    out: list[str] = []
    open_points: list[str] = []
    if not sigmas or 0.0 not in by_sigma:
        return ["The noise sweep has no σ = 0 cells: nothing can be concluded yet."]
    groups = group_cells([c for c in exp.cells if not c.model_options], inp.results)
    key0 = by_sigma[0.0]
    m0 = {m: _mean(groups.get((key0, m, (), "paper"))) for m in MODEL_NAMES}
    if m0["dt"] is None or m0["dlstm"] is None:
        open_points.append(
            "DT or DLSTM on the noise-free expert data is missing: the paper's comparison "
            "cannot be checked yet."
        )
    else:
        paper_dt = paper_value(inp.paper, "expert", "stabilize", "dt")
        paper_dlstm = paper_value(inp.paper, "expert", "stabilize", "dlstm")
        out.append(
            f"On the noise-free expert data (σ = 0) DT returns {m0['dt']:.3f} and DLSTM "
            f"{m0['dlstm']:.3f} (mean over seeds; the paper: DT {paper_dt}, DLSTM "
            f"{paper_dlstm})."
        )
        if m0["dt"] < FAILS and m0["dlstm"] < FAILS:
            out.append(
                f"Both fall below {FAILS} (rule: a model fails below {FAILS} of 6.0): the "
                "failure on these data is not the transformer's; DLSTM fails with it."
            )
        elif m0["dt"] < FAILS <= HOLDS <= m0["dlstm"]:
            out.append("DT fails and DLSTM holds: the paper's result is reproduced here.")
        out.extend(_seeds_at_zero(groups, key0))
    # A model "holds from σ" only where every smaller σ has its cells and fails there.
    parts, decided_by_data = [], False
    for model in MODEL_NAMES:
        means = [np.mean(v) if v else None for v in paper[model]]
        held = [i for i, m in enumerate(means) if m is not None and m >= HOLDS]
        if not held:
            continue
        first = held[0]
        below = means[:first]
        if all(m is not None for m in below):
            parts.append(f"{MODEL_NAMES[model]} from σ = {sigmas[first]:g} V")
            decided_by_data |= bool(below) and below[0] is not None and below[0] < FAILS
        else:
            missing = [f"{sigmas[i]:g}" for i, m in enumerate(below) if m is None]
            parts.append(
                f"{MODEL_NAMES[model]} at σ = {sigmas[first]:g} V (σ = {', '.join(missing)} "
                "missing)"
            )
    # the same data, where DLSTM holds and DT falls: what the architecture decides
    split = [
        (s, np.mean(paper["dt"][i]), np.mean(paper["dlstm"][i]), paper["dt"][i], paper["dlstm"][i])
        for i, s in enumerate(sigmas)
        if paper["dt"][i]
        and paper["dlstm"][i]
        and np.mean(paper["dlstm"][i]) >= HOLDS
        and np.mean(paper["dt"][i]) < FAILS
    ]
    if parts:
        text = (
            "With noise on the expert's command the models hold the pendulum (rule: mean over "
            f"seeds ≥ {HOLDS}): " + ", ".join(parts) + "."
        )
        if decided_by_data:
            text += (
                " The same model that fails on the noise-free data holds on noisy data: what "
                "decides the outcome is the data"
                + (", not the architecture." if not split else " (and, below, the architecture).")
            )
        out.append(text)
    else:
        open_points.append("No σ of the sweep has a model holding yet (cells missing or failing).")
    if split:
        out.append(
            "On the same data DLSTM holds and DT falls (rules as above) at "
            + ", ".join(
                f"σ = {s:g} V (DT {d:.3f} over {len(ds)} seed(s), DLSTM {lstm:.3f} over {len(ls)})"
                for s, d, lstm, ds, ls in split
            )
            + ": DT needs much noisier data than DLSTM to hold, so on these data the "
            "architecture matters too, in the direction of the paper."
        )
    out += _cap_statements(inp, sigmas, paper, release, key0)
    # fits and falls, or has not fitted
    loss_dt = [
        r["learning_curve"][-1]["loss"]
        for r in groups.get((key0, "dt", (), "paper"), Group((), [])).results.values()
    ]
    loss_lstm = [
        r["learning_curve"][-1]["loss"]
        for r in groups.get((key0, "dlstm", (), "paper"), Group((), [])).results.values()
    ]
    fitted = None
    if loss_dt and loss_lstm and m0["dt"] is not None and m0["dt"] < FAILS:
        ratio = np.mean(loss_dt) / np.mean(loss_lstm)
        fitted = bool(ratio < 3)
        verdict = (
            "DT fits its data about as well as DLSTM and still falls: a failure in closed loop, "
            "not of fitting"
            if ratio < 3
            else "DT has not fitted its data as DLSTM has: a failure of fitting at this budget"
        )
        out.append(
            f"Training loss at the end, σ = 0: DT {np.mean(loss_dt):.5f}, DLSTM "
            f"{np.mean(loss_lstm):.5f} V² (ratio {ratio:.1f}; rule: under 3 counts as fitted). "
            f"{verdict}."
        )
    # coverage
    cov = [(s, inp.datasets.get(by_sigma[s], {}).get("occupied_cells")) for s in sigmas]
    if all(c is not None for _, c in cov):
        out.append(
            "State coverage grows with σ (occupied cells of the 4-D grid: "
            + ", ".join(f"σ {s:g}: {c}" for s, c in cov)
            + ")."
        )
    labels = _groups(inp, "labels")
    lab = {m: _mean(g) for (_, m, _, _), g in labels.items()}
    if lab and all(v is not None for v in lab.values()):
        held = [MODEL_NAMES[m] for m, v in lab.items() if v >= HOLDS]
        out.append(
            "With the noisy run's states but the expert's clean labels (intended labels): "
            + ", ".join(f"{MODEL_NAMES[m]} {v:.3f}" for m, v in lab.items())
            + (
                f". {', '.join(held)} still hold: the spread of states, not the noise in the "
                "labels, is what the noise-free data lack."
                if held
                else ". None holds: the wider states alone do not suffice."
            )
        )
    else:
        open_points.append("The intended-label contrast is incomplete.")
    timestep, timestep_open = _timestep_statements(inp)
    out += timestep
    open_points += timestep_open
    out += rtg_statements(inp)
    cap_ruled_out = release["dt"][0] is not None and m0["dt"] is not None and m0["dt"] < FAILS
    out += _answer(inp, sigmas, paper, by_sigma, split, cap_ruled_out, fitted)
    missing = [c.id for c in exp.cells if c.id not in inp.results]
    if missing:
        open_points.append(
            f"{len(missing)} of {len(exp.cells)} cells are missing (listed in the "
            "tables); every statement above rests only on the cells present."
        )
    open_points.append(
        f"Budget: every cell trained for the `{inp.budget}` budget "
        f"({exp.budget(inp.budget).steps} steps), not the paper's; whether DT recovers at the "
        "paper's budget on noise-free data is not measured here."
    )
    return [*out, "**What the numbers cannot decide:** " + " ".join(open_points)]


RTG_EFFECT = 0.1  # a spread of the return over the target sweep above this share of the best counts


def rtg_statements(inp: Inputs) -> list[str]:
    """Whether the target return moves the return (the probes' sweep), per task and model.

    Rule: the target moves the return where the mean return over the sweep (targets from a
    quarter to 1.25 times the data's best return) spreads by more than ``RTG_EFFECT`` of the
    data's best return; otherwise the target has no effect there.
    """
    spreads: dict[tuple[str, str, str], list[tuple[int, float, float, float]]] = {}
    for probe in inp.probes.values():
        points, best = probe.get("rtg"), probe.get("best_return", 0.0)
        if not points or not best:
            continue
        cell = probe["cell"]
        if cell.get("model_options") or cell.get("batch_size"):
            continue  # the paper's recipe only, as the figure
        means = [p["mean"] for p in points]
        lowest = min(points, key=lambda p: p["target_return"])
        spreads.setdefault((cell["task"], cell["dataset"], cell["model"]), []).append(
            (cell["seed"], max(means) - min(means), lowest["mean"], best)
        )
    if not spreads:
        return []
    follows, ignores = [], []
    for (task, dataset, model), rows in sorted(spreads.items()):
        name = f"{MODEL_NAMES[model]} on {TASK_NAMES.get(task, task)} (`{dataset}`)"
        worst = max(r[1] for r in rows)
        seeds = ("seed " if len(rows) == 1 else "seeds ") + ", ".join(
            str(r[0]) for r in sorted(rows)
        )
        if any(spread > RTG_EFFECT * best for _, spread, _, best in rows):
            low = min(r[2] for r in rows)
            follows.append(
                f"{name} ({seeds}: the return spreads by up to {worst:.2f}, down to "
                f"{low:.2f} at the lowest target)"
            )
        else:
            ignores.append(f"{name} ({seeds}: spread ≤ {worst:.3f})")
    text = (
        "Return-to-go conditioning (rule: the target moves the return where the return over "
        f"the sweep spreads by more than {RTG_EFFECT:.0%} of the data's best return): "
    )
    parts = []
    if ignores:
        parts.append("no effect for " + "; ".join(ignores))
    if follows:
        parts.append("the target moves the return for " + "; ".join(follows))
    return [text + "; ".join(parts) + "."]
