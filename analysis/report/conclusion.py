"""The report's conclusion: statements derived from the numbers by stated rules, and what they
cannot decide."""

from __future__ import annotations

import numpy as np

from ctrlbox.analysis.report.inputs import Inputs
from ctrlbox.analysis.report.stats import (
    FAILS,
    HOLDS,
    ahead,
    count_below,
    paired,
    seed_state,
    seed_text,
    welch,
)
from ctrlbox.analysis.report.tables import noise_data, table_groups
from ctrlbox.analysis.results_table import (
    MODEL_NAMES,
    TASK_NAMES,
    Group,
    action_noise,
    group_cells,
    paper_number,
    paper_value,
)

__all__ = ["FAILS", "HOLDS", "budget_phrase", "conclusion", "earlier_answer_sigmas"]


def budget_phrase(inp: Inputs) -> str:
    """``at the `cpu` budget, 6,000 steps``: named in every answer sentence."""
    b = inp.experiment.budget(inp.budget)
    return f"at the `{b.name}` budget, {b.steps:,} steps"


def _seed_dict(g: Group | None) -> dict[int, float]:
    return {s: float(r["mean"]) for s, r in sorted(g.results.items())} if g is not None else {}


def _mean(g: Group | None) -> float | None:
    return float(np.mean(g.means)) if g is not None and g.means else None


def _seeds_at_zero(inp: Inputs, groups: dict, key0: str) -> list[str]:
    """How many seeds of DT and DLSTM hold on the noise-free data, and whether the two differ
    (Welch's test over seeds): a mean over three seeds between the two rules says less than the
    seeds themselves."""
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
    out = [
        f"Per seed at σ = 0, {budget_phrase(inp)} (rule: a seed holds at ≥ {HOLDS}): "
        + "; ".join(text)
        + "."
    ]
    (dt_held, _, dt_means), (dl_held, _, dl_means) = held["dt"], held["dlstm"]
    if dt_held == 0 and max(dt_means) < FAILS and dl_held > 0:
        w = welch(dl_means, dt_means)
        shown = (
            f"the direction of the paper's result holds ({w.text()})"
            if w.significant
            else f"the direction of the paper's result is suggested, not shown ({w.text()}: with "
            f"{len(dl_means)} and {len(dt_means)} seeds DLSTM's spread covers the difference)"
        )
        out.append(
            f"DT falls on every seed (best {max(dt_means):.3f}) where DLSTM holds on "
            f"{dl_held}: on the noise-free data, {budget_phrase(inp)}, {shown}. Its size does "
            f"not match the paper's: DLSTM's seeds spread from {min(dl_means):.3f} to "
            f"{max(dl_means):.3f}: whether DLSTM holds on these data is a matter of the seed."
        )
    return out


def _cap_statements(inp: Inputs, sigmas, by_sigma, key0: str) -> list[str]:
    """How much the released DT's ±1 V cap moves its return, seed against seed (release sN against
    paper sN), against the paper's DT gap; within seed noise where Welch's test of the release
    seeds against the paper seeds is not significant."""
    beyond = inp.datasets.get(key0, {}).get("fraction_beyond_1V")
    groups = group_cells(
        [c for c in inp.experiment.cells if c.dataset in by_sigma.values() and not c.model_options],
        inp.results,
    )
    text = f"The ±1 V cap of the released DT, {budget_phrase(inp)}: " + (
        f"the noise-free expert commands beyond ±1 V in {100 * beyond:.1f} % of its steps"
        if beyond is not None
        else "the share of the expert's commands beyond ±1 V is missing (no dataset statistics)"
    )
    effects = {}
    for s in sigmas:
        rel = _seed_dict(groups.get((by_sigma[s], "dt", (), "release")))
        pap = _seed_dict(groups.get((by_sigma[s], "dt", (), "paper")))
        d = paired(rel, pap)
        if d is not None:
            effects[s] = (d, rel, pap)
    if beyond is None and not effects:
        return []
    if effects:
        text += "; DT with the cap minus without, seed against seed: " + ", ".join(
            f"σ = {s:g}: {d.text()}" for s, (d, _, _) in effects.items()
        )
    if 0.0 in effects:
        d, rel, pap = effects[0.0]
        w = welch(list(rel.values()), list(pap.values()))
        if w.p is not None:
            text += (
                f". At σ = 0, {len(rel)} release seeds against {len(pap)} without the cap: "
                f"{w.text()}"
                + (
                    f": the cap's effect is within seed noise (DT's seeds without the cap spread "
                    f"from {min(pap.values()):.3f} to {max(pap.values()):.3f})"
                    if not w.significant
                    else ""
                )
            )
        p_dt = paper_number(inp.paper, "expert", "stabilize", "dt")
        p_dlstm = paper_number(inp.paper, "expert", "stabilize", "dlstm")
        if p_dt is not None and p_dlstm is not None and p_dlstm > p_dt:
            gap = p_dlstm - p_dt
            text += (
                f". At σ = 0 the cap moves DT's return by {d.mean:+.3f}, "
                f"{abs(d.mean) / gap:.0%} of the paper's DLSTM-DT gap "
                f"({p_dlstm:.2f} - {p_dt:.2f} = {gap:.2f})"
            )
        free_state, capped_state = seed_state(pap), seed_state(rel)
        if free_state == "falls":
            text += (
                f". Without the cap DT falls as well ({seed_text(pap)}; rule: a seed falls under "
                f"{FAILS}): the cap alone does not explain DT's failure"
            )
        elif capped_state == "falls" and free_state == "holds":
            text += f". Without the cap DT holds ({seed_text(pap)}): the cap explains its failure"
    return [text + "."]


def _timestep_statements(inp: Inputs) -> tuple[list[str], list[str]]:
    """Whether another timestep embedding of DT changes whether it holds: statements, open
    points. Rule: an option decides where DT with it holds on every seed (≥ HOLDS) and with
    N(0, 1) falls on every seed (< FAILS), or the other way round."""
    options = table_groups(inp, "timestep")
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
        b_state = seed_state(_seed_dict(b))
        deciding = [  # per seed: the option holds on every seed and N(0, 1) falls on every one
            str(init)
            for init, g in present
            if {seed_state(_seed_dict(g)), b_state} == {"holds", "falls"}
        ]
        # Short of deciding: an option under which DT no longer falls on any seed where it falls
        # on every seed with N(0, 1), by a significant margin (a return moved, not a rescue).
        lifted = []
        if b_state == "falls":
            b_values = list(_seed_dict(b).values())
            for init, g in present:
                seeds = _seed_dict(g)
                values = list(seeds.values())
                test = welch(values, b_values)
                rises = test.significant and test.mean_a > test.mean_b
                if rises and count_below(values, FAILS) == 0:
                    lifted.append(
                        f"with {init} it no longer falls on any seed, "
                        f"{seed_text(seeds)}, {test.text()}"
                    )
        if deciding:
            verdict = (
                f"the timestep embedding decides whether DT holds here ({', '.join(deciding)})"
            )
        elif lifted:
            verdict = "no option makes DT hold, but " + "; ".join(lifted)
        else:
            verdict = "no option of the embedding changes whether DT holds"
        out.append(
            f"DT's timestep embedding at σ = {sigma:g} V: " + ", ".join(parts) + f": {verdict}."
        )
    open_points = (
        ["The timestep-embedding cells are incomplete (" + "; ".join(missing) + ")."]
        if missing
        else []
    )
    return out, open_points


def earlier_answer_sigmas(inp: Inputs) -> list[float] | None:
    """The earlier answer's rule, kept so the report can say where the new rules move it: on the
    noise sweep's cells without model options, means over seeds; it answered "the transformer is
    not crucial, DT the weaker" where at some σ DLSTM's mean holds (≥ HOLDS) and DT's falls
    (< FAILS) and at no σ the other way round. The σ of that split, or None where it gave no
    answer."""
    sigmas, paper, _, _ = noise_data(inp)
    means = {m: [float(np.mean(v)) if v else None for v in paper[m]] for m in ("dt", "dlstm")}
    pairs = [
        (s, d, lstm)
        for s, d, lstm in zip(sigmas, means["dt"], means["dlstm"], strict=True)
        if d is not None and lstm is not None
    ]
    split = [s for s, d, lstm in pairs if lstm >= HOLDS and d < FAILS]
    dt_beats = [s for s, d, lstm in pairs if d >= HOLDS and lstm < FAILS]
    return split if split and not dt_beats else None


def conclusion(inp: Inputs) -> list[str]:
    """Statements the numbers support, each with the rule that made it; and what is open."""
    exp = inp.experiment
    sigmas, _, _, by_sigma = noise_data(inp)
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
        s0 = {m: _seed_dict(groups.get((key0, m, (), "paper"))) for m in ("dt", "dlstm")}
        if seed_state(s0["dt"]) == "falls" and seed_state(s0["dlstm"]) == "falls":
            out.append(
                f"Both fall below {FAILS} on every seed (rule: a seed fails below {FAILS} of "
                "6.0): the failure on these data is not the transformer's; DLSTM fails with it."
            )
        elif seed_state(s0["dt"]) == "falls" and seed_state(s0["dlstm"]) == "holds":
            out.append(
                "DT falls and DLSTM holds on every seed: the paper's result is reproduced here, "
                f"{budget_phrase(inp)}."
            )
        out.extend(_seeds_at_zero(inp, groups, key0))
    # per seed: at which σ a model holds on every seed, falls on every seed, or is mixed
    parts, decided_by_data = [], False
    for model in MODEL_NAMES:
        seeds = [_seed_dict(groups.get((by_sigma[s], model, (), "paper"))) for s in sigmas]
        states = [seed_state(v) for v in seeds]
        held = [i for i, st in enumerate(states) if st == "holds"]
        if not held:
            continue
        text = (
            f"{MODEL_NAMES[model]} holds on every seed at σ = "
            + ", ".join(f"{sigmas[i]:g}" for i in held)
            + " V"
        )
        mixed = [i for i, st in enumerate(states) if st == "mixed"]
        if mixed:
            text += " and " + "; ".join(f"at {sigmas[i]:g} V {seed_text(seeds[i])}" for i in mixed)
        missing = [f"{sigmas[i]:g}" for i, st in enumerate(states[: held[0]]) if st == "none"]
        if missing:
            text += f" (σ = {', '.join(missing)} missing)"
        parts.append(text)
        decided_by_data |= states[0] == "falls"
    # the same data, where DLSTM is ahead of DT (per seed and Welch): what the architecture decides
    split = []
    for s in sigmas:
        dt = _seed_dict(groups.get((by_sigma[s], "dt", (), "paper")))
        dl = _seed_dict(groups.get((by_sigma[s], "dlstm", (), "paper")))
        if dt and dl:
            sign, test = ahead(dl, dt, thresholds=True)
            if sign > 0:
                split.append((s, dt, dl, test))
    if parts:
        text = (
            f"With noise on the expert's command, {budget_phrase(inp)} (rule: a seed holds at "
            f"≥ {HOLDS}, falls below {FAILS}): " + "; ".join(parts) + "."
        )
        if decided_by_data:
            text += (
                " The same model that falls on every seed of the noise-free data holds on every "
                "seed of noisy data: what decides the outcome is the data"
                + (", not the architecture." if not split else " (and, below, the architecture).")
            )
        out.append(text)
    else:
        open_points.append("No σ of the sweep has a model holding yet (cells missing or failing).")
    if split:
        out.append(
            f"On the same data, {budget_phrase(inp)}, DLSTM is ahead of DT (rule: Welch p < 0.05 "
            "and more seeds holding) at "
            + "; ".join(
                f"σ = {s:g} V (DT {seed_text(dt)}; DLSTM {seed_text(dl)}; {test})"
                for s, dt, dl, test in split
            )
            + ": DT needs much noisier data than DLSTM to hold, so on these data the "
            "architecture matters too, in the direction of the paper."
        )
    out += _cap_statements(inp, sigmas, by_sigma, key0)
    # fits and falls, or has not fitted
    loss_dt = [
        r["learning_curve"][-1]["loss"]
        for r in groups.get((key0, "dt", (), "paper"), Group((), [])).results.values()
    ]
    loss_lstm = [
        r["learning_curve"][-1]["loss"]
        for r in groups.get((key0, "dlstm", (), "paper"), Group((), [])).results.values()
    ]
    if loss_dt and loss_lstm and m0["dt"] is not None and m0["dt"] < FAILS:
        ratio = np.mean(loss_dt) / np.mean(loss_lstm)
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
    labels = table_groups(inp, "labels")
    lab = {m: _seed_dict(g) for (_, m, _, _), g in labels.items()}
    if lab and all(lab.values()):
        held = [MODEL_NAMES[m] for m, v in lab.items() if seed_state(v) == "holds"]
        out.append(
            f"With the noisy run's states but the expert's clean labels (intended labels), "
            f"{budget_phrase(inp)}: "
            + "; ".join(f"{MODEL_NAMES[m]} {seed_text(v)}" for m, v in lab.items())
            + (
                f". {', '.join(held)} still hold on every seed: the spread of states, not the "
                "noise in the labels, is what the noise-free data lack for them."
                if held
                else ". None holds on every seed: the wider states alone do not suffice."
            )
        )
    else:
        open_points.append("The intended-label contrast is incomplete.")
    timestep, timestep_open = _timestep_statements(inp)
    out += timestep
    open_points += timestep_open
    out += rtg_statements(inp)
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
