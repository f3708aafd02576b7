"""The answer to the paper's question, one per environment and one overall, and the paper's
claims one row each: every sentence from a stated rule over the cells present, and the budget
named in each.

The rules, over training seeds (one number a seed, its mean over the evaluation episodes):

- *A seed holds* a stabilization at ≥ :data:`HOLDS` and *falls* below :data:`FAILS` (of 6.0). A
  model *holds* (*falls*) on some data where every seed present does; otherwise it is *mixed*,
  and the report says on how many of how many seeds it holds and falls.
- *A is ahead of B* on the same data where Welch's t-test of A's seeds against B's is
  significant (p < 0.05) with A's mean higher, and, on a stabilization, A holds on more seeds
  than B (a difference that does not change whether the pendulum stays up is not counted). Where
  p ≥ 0.05 the report says *not significant*, and the two are *not separated*.
- *The transformer matters* on some data where DLSTM is ahead of DT or DT of DLSTM (the paper's
  recipe, ``compat = paper``). A DT timestep option *explains* the gap where DLSTM is ahead of DT
  and DT with that option holds on every seed and DLSTM is not ahead of it: then the difference is
  DT's timestep embedding, not the transformer (DLSTM has none, see the paper's Section 2).
- *The data matters* for a model where it holds on every seed of one dataset and falls on every
  seed of another (stabilization), or (other tasks) where its returns on two datasets differ
  significantly (Welch).
- *The budget matters* where a cell's seeds at a budget of more steps differ significantly
  (Welch) from the same cell's seeds at this budget; not measured where no such result exists.
- Effects of one variant over another (the released code's cap) are paired seed against seed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ctrlbox.analysis.report.conclusion import budget_phrase, earlier_answer_sigmas
from ctrlbox.analysis.report.inputs import Inputs
from ctrlbox.analysis.report.stats import (
    HOLDS,
    ahead,
    count_at_least,
    paired,
    seed_state,
    seed_text,
    welch,
)
from ctrlbox.analysis.report.tables import md_table, noise_data
from ctrlbox.analysis.results_table import (
    MODEL_NAMES,
    TASK_NAMES,
    Group,
    action_noise,
    group_cells,
    mean_ci,
)

ENVIRONMENTS = ("stabilize", "swingup", "pendulum", "inverted-pendulum")
REPRODUCED = "reproduced"
NOT_REPRODUCED = "not reproduced"
CONDITIONAL = "reproduced only under stated conditions"
NOT_MEASURED = "not measured"
RTG_EFFECT = 0.1  # the rtg rule's share of the data's best return (as report_conclusion's)


def _seeds(g: Group | None) -> dict[int, float]:
    return {s: float(r["mean"]) for s, r in sorted(g.results.items())} if g is not None else {}


def _values(seeds: dict[int, float]) -> str:
    return ", ".join(f"{v:.3f}" for v in seeds.values())


def _sig(s: float) -> str:
    return f"σ = {s:g} V"


@dataclass
class EnvAnswer:
    """One environment's answer: sentences, and what the overall answer and claims read."""

    task: str
    measured: bool = False
    sentences: list[str] = field(default_factory=list)
    dlstm_ahead: list[str] = field(default_factory=list)  # where (data) DLSTM is ahead of DT
    dt_ahead: list[str] = field(default_factory=list)
    not_separated: list[str] = field(default_factory=list)
    explained: dict[str, str] = field(default_factory=dict)  # data -> DT option that closes it
    still_falls: dict[str, str] = field(default_factory=dict)  # data -> option that does not
    # data -> option measured there but not decided: not separated from DLSTM, not holding on
    # every seed (too few seeds, or seeds between the thresholds)
    undecided: dict[str, str] = field(default_factory=dict)
    timestep_measured: bool = False

    def open_gaps(self) -> list[str]:
        """Where DLSTM is ahead and a timestep option of DT was measured without deciding it:
        no option holds there (explained) and none stays behind DLSTM (still_falls)."""
        return [
            s
            for s in self.dlstm_ahead
            if s in self.undecided and s not in self.explained and s not in self.still_falls
        ]


# ---------------------------------------------------------------------- shared questions


def _budget_sentence(inp: Inputs, datasets: list[str], name: str) -> str:
    """Does the budget matter: the same groups at a budget of more steps, Welch, seed by seed."""
    exp = inp.experiment
    longer = sorted(
        (b for b in exp.budgets.values() if b.steps > exp.budget(inp.budget).steps),
        key=lambda b: b.steps,
    )
    if not longer:
        return f"{name}: does the budget matter? Not measured: the experiment has no longer budget."
    here = group_cells([c for c in exp.cells if c.dataset in datasets], inp.results)
    parts = []
    for b in longer:
        there = group_cells(
            [c for c in exp.cells if c.dataset in datasets], inp.other_budgets.get(b.name, {})
        )
        for key, g in there.items():
            a, h = _seeds(g), _seeds(here.get(key))
            if not a or not h:
                continue
            w = welch(list(a.values()), list(h.values()))
            label = f"`{key[0]}` {MODEL_NAMES[key[1]]}" + "".join(f" {k}={v}" for k, v in key[2])
            parts.append(
                f"{label} {key[3]}: {w.mean_a:.3f} over {len(a)} seed(s) at `{b.name}` "
                f"({b.steps:,} steps) against {w.mean_b:.3f} over {len(h)} ({w.text()})"
            )
    if not parts:
        names = ", ".join(f"`{b.name}` ({b.steps:,} steps)" for b in longer)
        return (
            f"{name}: does the budget matter? Not measured: no cell of these data has a result at "
            f"the {names} budget."
        )
    return f"{name}: does the budget matter? " + "; ".join(parts) + "."


def _env_name(task: str) -> str:
    return TASK_NAMES.get(task, task)


# ---------------------------------------------------------------------- Furuta stabilization


def stabilization_answer(inp: Inputs) -> EnvAnswer:
    exp = inp.experiment
    ans = EnvAnswer("stabilize")
    where = f"Furuta stabilization, {budget_phrase(inp)}"
    sigmas, _, _, by_sigma = noise_data(inp)
    groups = group_cells(
        [c for c in exp.cells if exp.datasets[c.dataset].task == "stabilize"], inp.results
    )
    sweep = {
        s: {m: _seeds(groups.get((by_sigma[s], m, (), "paper"))) for m in MODEL_NAMES}
        for s in sigmas
    }
    if not any(v for row in sweep.values() for v in row.values()):
        ans.sentences.append(f"{where}: not measured (no result of the stabilization cells).")
        return ans
    ans.measured = True
    # does the transformer matter: DLSTM against DT, σ by σ of the LQR's data, then on the PPO
    # expert's noise-free data (the paper's behaviour policy)
    compared = [(_sig(s), sweep[s]["dt"], sweep[s]["dlstm"]) for s in sigmas]
    compared += [
        (
            f"`{key}` (PPO's data)",
            *(_seeds(groups.get((key, m, (), "paper"))) for m in ("dt", "dlstm")),
        )
        for key in _ppo_stabilize(inp)
    ]
    rows = []
    for label, dt, dl in compared:
        if not dt or not dl:
            continue
        sign, test = ahead(dl, dt, thresholds=True)
        (ans.dlstm_ahead if sign > 0 else ans.dt_ahead if sign < 0 else ans.not_separated).append(
            label
        )
        verdict = {1: "DLSTM ahead", -1: "DT ahead", 0: "not separated"}[sign]
        rows.append(f"{label}: {verdict} (DLSTM {seed_text(dl)}; DT {seed_text(dt)}; {test})")
    # DT's timestep embedding, where its cells exist
    ts_parts, ts_open = [], []
    for (dataset, model, options, compat), g in groups.items():
        init = dict(options).get("timestep_init")
        if (
            model != "dt"
            or compat != "paper"
            or init is None
            or set(dict(options)) != {"timestep_init"}
        ):
            continue
        s = action_noise(exp, dataset)
        label = _sig(s) if by_sigma.get(s) == dataset else f"`{dataset}`"
        v = _seeds(g)
        if not v:
            ts_open.append(f"{label}: timestep {init}")
            continue
        ans.timestep_measured = True
        base = _seeds(groups.get((dataset, "dt", (), "paper")))
        dl = _seeds(groups.get((dataset, "dlstm", (), "paper")))
        text = f"{label}, DT with timestep {init} {seed_text(v)}"
        if base:
            sign, test = ahead(v, base, thresholds=True)
            text += (
                f" against N(0, 1) {seed_text(base)}: "
                + {1: "ahead", -1: "behind", 0: "not separated"}[sign]
                + f" ({test})"
            )
        if dl and label in ans.dlstm_ahead:
            gap, _ = ahead(dl, v, thresholds=True)
            if seed_state(v) == "holds" and gap <= 0:
                ans.explained[label] = str(init)
                text += (
                    "; DLSTM is not ahead of it: the DT-DLSTM gap here is DT's timestep embedding"
                )
            elif gap > 0:  # tested: the seeds the comparison rules ask for
                ans.still_falls.setdefault(label, str(init))
                text += "; DLSTM stays ahead of it"
            else:
                ans.undecided[label] = " or ".join(
                    filter(None, (ans.undecided.get(label), str(init)))
                )
                text += "; not separated from DLSTM (too few seeds or no significant gap)"
        ts_parts.append(text)
    # the answer to the transformer question
    gap = [s for s in ans.dlstm_ahead if s not in ans.explained]
    if rows:
        text = f"{where}: does the transformer matter? " + "; ".join(rows) + ". "
        if ans.dt_ahead and not ans.dlstm_ahead:
            text += (
                "The transformer helps here: DT is ahead of DLSTM at "
                + ", ".join(ans.dt_ahead)
                + "."
            )
        elif ans.dlstm_ahead and not gap:
            text += (
                "DT's failure is its timestep embedding, not the transformer: at "
                + ", ".join(ans.dlstm_ahead)
                + " DT with "
                + ", ".join(f"timestep {ans.explained[s]}" for s in ans.dlstm_ahead)
                + " holds where DLSTM is ahead of DT with the original N(0, 1) embedding."
            )
        elif gap and not ans.dt_ahead:
            text += (
                "The transformer is not crucial here, and where the two differ it is the weaker "
                "sequence model: DLSTM is ahead at " + ", ".join(gap) + ", DT nowhere"
            )
            unexplained = [s for s in gap if s not in ans.still_falls and s not in ans.undecided]
            if ans.explained:
                text += (
                    "; at " + ", ".join(ans.explained) + " the gap is DT's timestep embedding "
                    "instead (a timestep option of DT holds there)"
                )
            open_gap = ans.open_gaps()
            if open_gap:
                text += "; at " + ", ".join(open_gap) + _undecided_text(ans, open_gap)
            if unexplained:
                text += (
                    "; whether DT's timestep embedding accounts for the gap is not measured at "
                    + ", ".join(unexplained)
                )
            text += "."
        elif gap and ans.dt_ahead:
            text += (
                "The answer depends on the data: DLSTM is ahead at "
                + ", ".join(gap)
                + ", DT at "
                + ", ".join(ans.dt_ahead)
                + "."
            )
        else:
            text += (
                "At no σ are DT and DLSTM separated: by these numbers the transformer does not "
                "matter here."
            )
        ans.sentences.append(text)
    else:
        ans.sentences.append(
            f"{where}: does the transformer matter? Not measured (DT or DLSTM missing at every σ)."
        )
    # what is ruled out as DT's cause on the noise-free data (the cap, fitting)
    if 0.0 in by_sigma and seed_state(sweep[0.0]["dt"]) == "falls":
        key0, ruled = by_sigma[0.0], []
        rel = _seeds(groups.get((key0, "dt", (), "release")))
        d = paired(rel, sweep[0.0]["dt"])
        if d is not None:
            w = welch(list(rel.values()), list(sweep[0.0]["dt"].values()))
            ruled.append(
                "the released code's ±1 V cap (DT without it falls on every seed; the cap's "
                f"effect {d.text()}, {w.text()}"
                + ("" if w.significant or w.p is None else ": within seed noise")
                + ")"
            )
        loss = {
            m: [
                r["learning_curve"][-1]["loss"]
                for r in groups[(key0, m, (), "paper")].results.values()
            ]
            for m in ("dt", "dlstm")
            if (key0, m, (), "paper") in groups and groups[(key0, m, (), "paper")].results
        }
        if len(loss) == 2 and sum(loss["dlstm"]) > 0:
            ratio = (sum(loss["dt"]) / len(loss["dt"])) / (sum(loss["dlstm"]) / len(loss["dlstm"]))
            if ratio < 3:
                ruled.append(
                    f"a failure to fit the data (final training loss DT/DLSTM {ratio:.1f}; rule: "
                    "under 3 counts as fitted)"
                )
        if ruled:
            ans.sentences.append(
                f"{where}: ruled out as the cause of DT's fall on the noise-free data: "
                + "; ".join(ruled)
                + "."
            )
    # the earlier rule, for the record
    old = earlier_answer_sigmas(inp)
    new = [s for s in ans.dlstm_ahead if s not in ans.explained]
    old_labels = [_sig(s) for s in old] if old is not None else None
    if old_labels is None:
        ans.sentences.append(
            f"{where}: the earlier rule (means over seeds, cells without model options only) "
            "gave no answer."
            + (f" These rules find DLSTM ahead at {', '.join(new)}." if new else "")
        )
    else:
        moved = []
        dropped = [s for s in old_labels if s not in new]
        added = [s for s in new if s not in old_labels]
        for s in dropped:
            why = (
                f"a timestep option of DT ({ans.explained[s]}) holds there"
                if s in ans.explained
                else "per seed and by Welch's test the two are not separated there"
            )
            moved.append(f"{s} dropped ({why})")
        moved += [f"{s} added" for s in added]
        moved += [
            f"{s} no longer decided (DT with timestep {ans.undecided[s]} is not separated from "
            "DLSTM there)"
            for s in old_labels
            if s in ans.open_gaps()
        ]
        ans.sentences.append(
            f"{where}: the earlier rule (means over seeds, cells without model options only) "
            "answered that DLSTM holds where DT falls at "
            + ", ".join(old_labels)
            + (": these rules " + ("move it: " + "; ".join(moved) if moved else "keep it"))
            + (
                "; they also test σ = 0, the paper's own data, where the earlier rule's "
                "'direction of the paper's result holds' rested on means over seeds"
                if _sig(0.0) in ans.not_separated
                else ""
            )
            + "."
        )
    # does the timestep embedding matter
    if ts_parts:
        ans.sentences.append(
            f"{where}: does DT's timestep embedding matter? "
            + "; ".join(ts_parts)
            + "."
            + (" Cells without results: " + "; ".join(ts_open) + "." if ts_open else "")
        )
    else:
        ans.sentences.append(
            f"{where}: does DT's timestep embedding matter? Not measured"
            + (" (no results yet: " + "; ".join(ts_open) + ")" if ts_open else "")
            + "."
        )
    ans.sentences.append(_data_sentence(inp, where, sigmas, by_sigma, sweep, groups))
    keys = list(
        dict.fromkeys(c.dataset for c in exp.cells if exp.datasets[c.dataset].task == "stabilize")
    )
    ans.sentences.append(_budget_sentence(inp, keys, where))
    return ans


def _data_sentence(inp, where, sigmas, by_sigma, sweep, groups) -> str:
    """Does the data matter: per model, a σ where it holds on every seed and one where it falls
    on every seed (Welch between the two); the intended-label contrast; coverage."""
    exp = inp.experiment
    parts = []
    for m in MODEL_NAMES:
        held = [s for s in sigmas if seed_state(sweep[s][m]) == "holds"]
        fell = [s for s in sigmas if seed_state(sweep[s][m]) == "falls"]
        mixed = [s for s in sigmas if seed_state(sweep[s][m]) == "mixed"]
        if not held and not fell and not mixed:
            continue
        text = f"{MODEL_NAMES[m]} holds on every seed at " + (
            ", ".join(f"{s:g}" for s in held) + " V" if held else "no σ"
        )
        if fell:
            text += ", falls on every seed at " + ", ".join(f"{s:g}" for s in fell) + " V"
        if mixed:
            text += ", mixed at " + ", ".join(f"{s:g} V ({seed_text(sweep[s][m])})" for s in mixed)
        if held and fell:
            w = welch(list(sweep[fell[0]][m].values()), list(sweep[held[0]][m].values()))
            text += f" (σ {fell[0]:g} against {held[0]:g}: {w.text()}): the data decide"
        parts.append(text)
    text = f"{where}: does the data matter? "
    text += ("; ".join(parts) + ".") if parts else "The noise sweep is not measured."
    # the intended-label contrast: the 0.5 V run's states with the expert's clean labels
    intended = [
        k
        for k, spec in exp.datasets.items()
        if spec.task == "stabilize" and spec.options.get("action_labels") == "intended"
    ]
    lab = []
    for key in intended:
        applied = by_sigma.get(action_noise(exp, key))
        for m in MODEL_NAMES:
            i = _seeds(groups.get((key, m, (), "paper")))
            a = sweep.get(action_noise(exp, key), {}).get(m, {}) if applied else {}
            if not i or not a:
                continue
            si, sa = seed_state(i), seed_state(a)
            clean = sweep.get(0.0, {}).get(m, {})
            if len(i) < len(a):
                verdict = f"not decided yet ({len(i)} of {len(a)} seeds)"
            elif seed_state(clean) == "holds":
                verdict = (
                    "not informative: it holds on the noise-free data too, so it needs neither "
                    "the noise's labels nor its states"
                )
            elif si == "holds" and sa == "holds":
                verdict = "label noise is not needed, the states' spread suffices"
            elif sa == "holds" and si == "falls":
                verdict = "the noise in the labels itself is what it needs"
            else:
                verdict = "not decided by the rule"
            lab.append(
                f"{MODEL_NAMES[m]} with intended labels {seed_text(i)}, with the "
                f"applied ones {seed_text(a)}: {verdict}"
            )
    text += (
        " Labels (the 0.5 V run's states, the expert's command before the noise): "
        + "; ".join(lab)
        + "."
        if lab
        else " Labels: not measured (no intended-label results yet)."
    )
    cov = [(s, inp.datasets.get(by_sigma[s], {}).get("occupied_cells")) for s in sigmas]
    cov = [(s, c) for s, c in cov if c is not None]
    if len(cov) >= 2:
        text += (
            f" Coverage (occupied cells of the 4-D state grid) grows from {cov[0][1]} at σ = "
            f"{cov[0][0]:g} to {cov[-1][1]} at {cov[-1][0]:g} V; the sweep moves coverage and "
            "label noise together, so it alone cannot say which of the two the models need."
        )
    return text


# ---------------------------------------------------------------------- the other environments


def env_answer(inp: Inputs, task: str) -> EnvAnswer:
    """DT against DLSTM on each dataset of ``task`` (Welch, no hold/fall thresholds: returns of
    other tasks have other scales), the datasets against each other, the timestep embedding and
    the budget."""
    exp = inp.experiment
    ans = EnvAnswer(task)
    where = f"{_env_name(task)}, {budget_phrase(inp)}"
    keys = [k for k, spec in exp.datasets.items() if spec.task == task]
    cells = [c for c in exp.cells if c.dataset in keys]
    groups = group_cells(cells, inp.results)
    plain = {(d, m): _seeds(g) for (d, m, o, c), g in groups.items() if not o and c == "paper"}
    if not any(plain.values()):
        planned = "cells planned, no results yet" if cells else "no cells in the experiment"
        ans.sentences.append(f"{where}: not measured ({planned}).")
        return ans
    ans.measured = True
    rows, missing = [], []
    for d in keys:
        dt, dl = plain.get((d, "dt"), {}), plain.get((d, "dlstm"), {})
        if (d, "dt") in plain and (d, "dlstm") in plain and (not dt or not dl):
            missing.append(f"`{d}`")
        if not dt or not dl:
            continue
        sign, test = ahead(dl, dt, thresholds=False)
        (ans.dlstm_ahead if sign > 0 else ans.dt_ahead if sign < 0 else ans.not_separated).append(
            f"`{d}`"
        )
        verdict = {1: "DLSTM ahead", -1: "DT ahead", 0: "not separated"}[sign]
        rows.append(f"`{d}`: {verdict} (DLSTM {_values(dl)}; DT {_values(dt)}; {test})")
    text = f"{where}: does the transformer matter? "
    if rows:
        text += "; ".join(rows) + ". "
        if ans.dlstm_ahead and not ans.dt_ahead:
            text += (
                "The transformer is not crucial here: DLSTM is ahead on "
                + ", ".join(ans.dlstm_ahead)
                + ", DT nowhere."
            )
        elif ans.dt_ahead and not ans.dlstm_ahead:
            text += "The transformer helps here: DT is ahead on " + ", ".join(ans.dt_ahead) + "."
        elif ans.dt_ahead:
            text += "The answer depends on the data."
        else:
            text += "DT and DLSTM are not separated on any dataset measured."
    else:
        text += "Not measured (no dataset has both DT and DLSTM results)."
    if missing:
        text += " Not measured: " + ", ".join(missing) + "."
    ans.sentences.append(text)
    ts = [g for (d, m, o, c), g in groups.items() if m == "dt" and dict(o).get("timestep_init")]
    ans.sentences.append(
        f"{where}: does DT's timestep embedding matter? "
        + ("Its cells: see the timestep table." if ts else "Not measured (no timestep cells).")
    )
    # does the data matter: each model on two datasets
    data_parts = []
    for m in MODEL_NAMES:
        present = [(d, plain[(d, m)]) for d in keys if plain.get((d, m))]
        for i in range(len(present)):
            for j in range(i + 1, len(present)):
                (da, a), (db, b) = present[i], present[j]
                w = welch(list(a.values()), list(b.values()))
                data_parts.append(
                    f"{MODEL_NAMES[m]} `{da}` {w.mean_a:.3f} against `{db}` {w.mean_b:.3f} "
                    f"({w.text()})"
                )
    ans.sentences.append(
        f"{where}: does the data matter? "
        + ("; ".join(data_parts) + "." if data_parts else "Not measured (one dataset measured).")
    )
    ans.sentences.append(_budget_sentence(inp, keys, where))
    return ans


def answers(inp: Inputs) -> dict[str, EnvAnswer]:
    return {
        t: stabilization_answer(inp) if t == "stabilize" else env_answer(inp, t)
        for t in ENVIRONMENTS
    }


def _undecided_text(ans: EnvAnswer, labels: list[str]) -> str:
    opts = ", ".join(f"timestep {ans.undecided[s]}" for s in labels)
    return (
        f" DT with {opts} is no longer behind DLSTM by the rules but does not hold on every "
        "seed: whether the transformer or DT's timestep embedding makes the gap there is not "
        "decided at these seeds"
    )


def overall_answer(inp: Inputs, per_env: dict[str, EnvAnswer]) -> str:
    """One answer from the environments' answers: where DLSTM is ahead, where DT, where neither,
    and which environments are not measured."""
    measured = [t for t, a in per_env.items() if a.measured]
    unmeasured = [_env_name(t) for t, a in per_env.items() if not a.measured]
    where_dl = [
        f"{_env_name(t)} ({', '.join(s for s in a.dlstm_ahead if s not in a.explained)})"
        for t, a in per_env.items()
        if [s for s in a.dlstm_ahead if s not in a.explained]
    ]
    where_dt = [
        f"{_env_name(t)} ({', '.join(a.dt_ahead)})" for t, a in per_env.items() if a.dt_ahead
    ]
    explained = [
        f"{_env_name(t)} ({', '.join(a.explained)})" for t, a in per_env.items() if a.explained
    ]
    head = f"**Overall, {budget_phrase(inp)}:** "
    if not measured:
        return head + "not measured (no environment has results)."
    if where_dl and not where_dt:
        text = (
            "the transformer is not crucial: where DT and DLSTM differ by the rules, DLSTM is "
            "ahead (" + "; ".join(where_dl) + ") and DT nowhere."
        )
    elif where_dt and not where_dl:
        text = "the transformer helps: DT is ahead in " + "; ".join(where_dt) + "."
    elif where_dt and where_dl:
        text = (
            "it depends on the environment: DLSTM ahead in "
            + "; ".join(where_dl)
            + ", DT in "
            + "; ".join(where_dt)
            + "."
        )
    elif explained:
        text = "DT's failures are its timestep embedding, not the transformer."
    else:
        text = "DT and DLSTM are not separated anywhere measured: the transformer does not matter."
    if explained:
        text += " Where DT's timestep embedding accounts for the gap: " + "; ".join(explained) + "."
    open_gap = [
        f"{_env_name(t)} ({', '.join(a.open_gaps())})" for t, a in per_env.items() if a.open_gaps()
    ]
    if open_gap:
        text += (
            " Not decided, where DT without its original timestep embedding is no longer behind "
            "DLSTM but does not hold on every seed: " + "; ".join(open_gap) + "."
        )
    apart = [
        f"{_env_name(t)} ({', '.join(a.not_separated)})"
        for t, a in per_env.items()
        if a.not_separated
    ]
    if apart:
        text += (
            " Not separated (Welch p ≥ 0.05, or no more seeds holding): " + "; ".join(apart) + "."
        )
    text += " Measured: " + ", ".join(_env_name(t) for t in measured) + "."
    if unmeasured:
        text += " Not measured: " + ", ".join(unmeasured) + "."
    return head + text


def answer_section(inp: Inputs) -> list[str]:
    per_env = answers(inp)
    out = []
    for t in ENVIRONMENTS:
        out += per_env[t].sentences
    return [*out, overall_answer(inp, per_env)]


# ---------------------------------------------------------------------- the paper's claims


def _plain_groups(inp: Inputs, tables=("expert", "replay")) -> dict[tuple, Group]:
    exp = inp.experiment
    return {
        k: g
        for k, g in group_cells([c for c in exp.cells if c.table in tables], inp.results).items()
        if not k[2] and k[3] == "paper"
    }


def _rests(dataset: str, model: str, seeds: dict[int, float]) -> str:
    return f"`{dataset}` {MODEL_NAMES[model]} ×{len(seeds)}"


def _ppo_stabilize(inp: Inputs) -> list[str]:
    """The noise-free stabilization datasets of the paper's expert table from PPO, the paper's
    own behaviour policy (the noise sweep's data come from the LQR)."""
    exp = inp.experiment
    return [
        key
        for key, spec in exp.datasets.items()
        if spec.task == "stabilize"
        and spec.behavior == "ppo"
        and not spec.options.get("action_noise")
        and any(c.dataset == key and c.table == "expert" for c in exp.cells)
    ]


def claim_dt_fails(inp: Inputs) -> tuple[str, str]:
    """DT falls on every seed of the noise-free stabilization data: reproduced; conditional where
    it holds on every seed of other (noisier) data, where it does not fall on every seed of the
    PPO expert's data (the paper's behaviour policy), or where no seed holds but not all fall;
    not reproduced where a seed of the noise-free LQR data holds."""
    sigmas, _, _, by_sigma = noise_data(inp)
    if 0.0 not in by_sigma:
        return NOT_MEASURED, "no noise-free stabilization data"
    groups = _plain_groups(inp, ("expert", "noise"))
    dt0 = _seeds(groups.get((by_sigma[0.0], "dt", (), "paper")))
    if not dt0:
        return NOT_MEASURED, f"`{by_sigma[0.0]}` DT: no results"
    rests = [_rests(by_sigma[0.0], "dt", dt0)]
    holds_elsewhere = []
    for s in sigmas[1:]:
        v = _seeds(groups.get((by_sigma[s], "dt", (), "paper")))
        if v:
            rests.append(_rests(by_sigma[s], "dt", v))
            if seed_state(v) == "holds":
                holds_elsewhere.append(f"{s:g}")
    ppo_texts, ppo_fall = [], True
    for key in _ppo_stabilize(inp):
        v = _seeds(groups.get((key, "dt", (), "paper")))
        if v:
            rests.append(_rests(key, "dt", v))
            ppo_texts.append(f"DT {seed_text(v)} on the PPO expert's data (`{key}`)")
            ppo_fall &= seed_state(v) == "falls"
    state = seed_state(dt0)
    text = "; ".join([f"DT {seed_text(dt0)} on the LQR's noise-free data", *ppo_texts])
    if count_at_least(list(dt0.values()), HOLDS):
        return NOT_REPRODUCED, f"{text}; " + ", ".join(rests)
    if state == "falls" and not holds_elsewhere and ppo_fall:
        return REPRODUCED, f"{text}; " + ", ".join(rests)
    cond = [text]
    if holds_elsewhere:
        cond.append(f"DT holds on every seed at σ = {', '.join(holds_elsewhere)} V")
    return CONDITIONAL, "; ".join(cond) + "; " + ", ".join(rests)


def _envs_of(inp: Inputs) -> dict[str, list[str]]:
    """task -> datasets of the paper's tables (expert, replay)."""
    exp = inp.experiment
    out: dict[str, list[str]] = {t: [] for t in ENVIRONMENTS}
    for c in exp.cells:
        if c.table in ("expert", "replay") and c.dataset not in out.setdefault(
            exp.datasets[c.dataset].task, []
        ):
            out[exp.datasets[c.dataset].task].append(c.dataset)
    return out


def _per_env_claim(inp: Inputs, a_model: str, judge) -> tuple[str, str]:
    """A claim checked on each dataset of the paper's tables: ``judge(groups, dataset)`` gives
    (True / False / None (not measured), text). Reproduced where it holds everywhere and every
    environment is measured; conditional where it holds in some (or all measured, some not)."""
    groups = _plain_groups(inp)
    held, broke, rests, envs_measured = [], [], [], set()
    for task, datasets in _envs_of(inp).items():
        for d in datasets:
            ok, text = judge(groups, d)
            if ok is None:
                continue
            envs_measured.add(task)
            (held if ok else broke).append(text)
            rests.append(text)
    if not rests:
        return NOT_MEASURED, "no dataset of the paper's tables has the cells"
    missing = [_env_name(t) for t in ENVIRONMENTS if t not in envs_measured]
    detail = "; ".join(rests) + (f"; not measured: {', '.join(missing)}" if missing else "")
    if not broke:
        return (REPRODUCED if not missing else CONDITIONAL), detail
    if not held:
        return NOT_REPRODUCED, detail
    return CONDITIONAL, detail


def claim_dlstm_matches(inp: Inputs) -> tuple[str, str]:
    """DLSTM matches or beats DT on a dataset where DT is not ahead (Welch, p < 0.05)."""

    def judge(groups, d):
        dt, dl = (
            _seeds(groups.get((d, "dt", (), "paper"))),
            _seeds(groups.get((d, "dlstm", (), "paper"))),
        )
        if not dt or not dl:
            return None, ""
        sign, test = ahead(dl, dt, thresholds=False)
        word = {1: "DLSTM ahead", 0: "not separated", -1: "DT ahead"}[sign]
        return sign >= 0, f"`{d}` DLSTM ×{len(dl)} against DT ×{len(dt)}: {word} ({test})"

    return _per_env_claim(inp, "dlstm", judge)


def claim_bc_competitive(inp: Inputs) -> tuple[str, str]:
    """BC is competitive on a dataset where the better (by mean) of DT and DLSTM is not ahead of
    it (Welch, p < 0.05)."""

    def judge(groups, d):
        bc = _seeds(groups.get((d, "bc", (), "paper")))
        seq = {m: _seeds(groups.get((d, m, (), "paper"))) for m in ("dt", "dlstm")}
        seq = {m: v for m, v in seq.items() if v}
        if not bc or not seq:
            return None, ""
        best = max(seq, key=lambda m: sum(seq[m].values()) / len(seq[m]))
        sign, test = ahead(seq[best], bc, thresholds=False)
        word = (
            f"{MODEL_NAMES[best]} ahead of BC"
            if sign > 0
            else ("BC ahead" if sign < 0 else "not separated")
        )
        return sign <= 0, (
            f"`{d}` BC ×{len(bc)} against {MODEL_NAMES[best]} ×{len(seq[best])}: {word} ({test})"
        )

    return _per_env_claim(inp, "bc", judge)


def claim_rtg(inp: Inputs) -> tuple[str, str]:
    """No influence where no probe of the paper's recipe spreads by more than RTG_EFFECT of the
    data's best return over its target sweep; conditional where some do; not reproduced where
    every probed (dataset, model) does."""
    rows: dict[tuple[str, str], list[bool]] = {}
    for probe in inp.probes.values():
        points, best = probe.get("rtg"), probe.get("best_return", 0.0)
        cell = probe["cell"]
        if not points or not best or cell.get("model_options") or cell.get("batch_size"):
            continue
        means = [p["mean"] for p in points]
        rows.setdefault((cell["dataset"], cell["model"]), []).append(
            max(means) - min(means) > RTG_EFFECT * best
        )
    if not rows:
        return NOT_MEASURED, "no probe with a return-to-go sweep"
    moved = [
        f"`{d}` {MODEL_NAMES[m]} ({sum(v)} of {len(v)} seeds)"
        for (d, m), v in sorted(rows.items())
        if any(v)
    ]
    still = [
        f"`{d}` {MODEL_NAMES[m]} ×{len(v)}" for (d, m), v in sorted(rows.items()) if not any(v)
    ]
    detail = (
        f"probes (rule: the return spreads over the target sweep by more than {RTG_EFFECT:.0%} of "
        "the data's best return): "
        + ("no influence for " + ", ".join(still) if still else "")
        + ("; " if still and moved else "")
        + ("the target moves the return for " + ", ".join(moved) if moved else "")
    )
    if not moved:
        return REPRODUCED, detail
    return (CONDITIONAL if still else NOT_REPRODUCED), detail


def claim_dlstm_faster(inp: Inputs) -> tuple[str, str]:
    """DLSTM (the paper's window mode) faster than DT: its median per-step time below DT's in every
    runtime measured; conditional where in some; the ratio beside it (the paper: DT about twice)."""
    rows = {(r["model"], r["runtime"]): r for r in inp.latency}
    runtimes = sorted({rt for m, rt in rows if (("dt", rt) in rows and ("dlstm", rt) in rows)})
    if not runtimes:
        return NOT_MEASURED, f"no DT and DLSTM rows in `{inp.results_dir}/latency.json`"
    faster, parts = [], []
    for rt in runtimes:
        dt, dl = rows[("dt", rt)]["p50_ms"], rows[("dlstm", rt)]["p50_ms"]
        faster.append(dl < dt)
        parts.append(f"{rt}: DT {dt:.2f} ms, DLSTM {dl:.2f} ms p50 (DT/DLSTM {dt / dl:.2f}x)")
    detail = "`latency.json`, batch 1, one thread: " + "; ".join(parts)
    stream = [r for (m, _), r in rows.items() if m == "dlstm streaming"]
    if stream:
        detail += "; ctrlbox's streaming DLSTM (not the paper's): " + ", ".join(
            f"{r['runtime']} {r['p50_ms']:.2f} ms" for r in stream
        )
    if all(faster):
        return REPRODUCED, detail
    return (CONDITIONAL if any(faster) else NOT_REPRODUCED), detail


def _rig_kind(row: str) -> str:
    low = row.lower()
    if "taken over" in low or "takeover" in low:
        return "takeover"
    return "swingup-pd" if "pd" in low else "swingup"


def claim_real_system(inp: Inputs) -> tuple[str, str]:
    """The rig rows (paper compat: rows not named "release"), DLSTM: a kind of row (swing-up,
    swing-up with PD handover, take-over) reproduces the paper's DLSTM where some row's 95 %
    interval over seeds reaches the paper's value; DT's part is not measured where no DT row
    exists."""
    from ctrlbox.analysis.report.tables import rig_seed

    found: dict[str, dict[int, float]] = {}
    for r in inp.rig:
        found.setdefault(r["row"], {})[rig_seed(r)] = float(r["mean"])
    rows = [row for row in inp.experiment.rig if "release" not in row["row"].lower()]
    if not any(found.get(row["row"]) for row in rows):
        return NOT_MEASURED, "no rig results"
    kinds: dict[str, list[tuple[str, bool]]] = {}
    for row in rows:
        seeds = found.get(row["row"])
        if not seeds:
            continue
        kind = _rig_kind(row["row"])
        paper = next(
            (
                float(e["mean"])
                for e in inp.paper.get("rig", [])
                if e.get("row") == kind and e.get("model") == "dlstm"
            ),
            None,
        )
        if paper is None:
            continue
        mean, lo, hi = mean_ci(list(seeds.values()))
        reaches = hi >= paper
        kinds.setdefault(kind, []).append(
            (
                f"{row['row']} ×{len(seeds)}: {mean:.3f} [{lo:.3f}, {hi:.3f}] against the paper's "
                f"{paper:.2f}" + ("" if reaches else ", below"),
                reaches,
            )
        )
    if not kinds:
        return NOT_MEASURED, "no rig row of a kind the paper reports"
    ok = {k: any(r for _, r in v) for k, v in kinds.items()}
    has_dt = any("dt" in row["cell"].split(".")[1:2] for row in inp.experiment.rig)
    detail = (
        "rule: a kind of row reproduces the paper's DLSTM where a row's 95 % interval over "
        "seeds reaches the paper's value; " + "; ".join(t for v in kinds.values() for t, _ in v)
    )
    if not has_dt:
        detail += "; DT on the rig: not measured (no DT row)"
    if all(ok.values()) and len(ok) == 3 and has_dt:
        return REPRODUCED, detail
    if not any(ok.values()):
        return NOT_REPRODUCED, detail
    return CONDITIONAL, detail


def claim_framework(inp: Inputs, stab: EnvAnswer) -> tuple[str, str]:
    """Where DLSTM is ahead of DT on stabilization and a DT timestep option was trained there:
    reproduced where DLSTM stays ahead of it (the sequence model accounts for the gap), not
    reproduced where it holds (the timestep embedding does)."""
    if not stab.dlstm_ahead:
        return NOT_MEASURED, "DLSTM is ahead of DT nowhere on stabilization"
    undecided = [
        f"{s}: DT with timestep {o} not separated from DLSTM, not holding on every seed"
        for s, o in stab.undecided.items()
        if s in stab.dlstm_ahead
    ]
    if not stab.explained and not stab.still_falls:
        return NOT_MEASURED, "; ".join(
            [
                "no DT timestep-option result, with the seeds a test needs, that decides where "
                "DLSTM is ahead of DT (" + ", ".join(stab.dlstm_ahead) + ")",
                *undecided,
            ]
        )
    parts = [f"{s}: DT with timestep {o} holds" for s, o in stab.explained.items()]
    parts += [
        f"{s}: DLSTM stays ahead of DT with timestep {o}" for s, o in stab.still_falls.items()
    ]
    parts += undecided
    detail = "; ".join(parts)
    if not stab.explained:
        return REPRODUCED, detail
    return (CONDITIONAL if stab.still_falls else NOT_REPRODUCED), detail


def claims_rows(inp: Inputs) -> list[tuple[str, str, str, str]]:
    """(key, claim, verdict, what it rests on) for each claim of ``paper_values.toml``."""
    stab = stabilization_answer(inp)
    rules = {
        "dt-fails-stabilize": lambda: claim_dt_fails(inp),
        "dlstm-matches-dt": lambda: claim_dlstm_matches(inp),
        "bc-competitive": lambda: claim_bc_competitive(inp),
        "rtg-no-influence": lambda: claim_rtg(inp),
        "dlstm-faster": lambda: claim_dlstm_faster(inp),
        "real-system": lambda: claim_real_system(inp),
        "framework-not-transformer": lambda: claim_framework(inp, stab),
    }
    out = []
    for claim in inp.paper.get("claims", []):
        rule = rules.get(claim.get("key", ""))
        verdict, rests = rule() if rule else (NOT_MEASURED, "no rule for this claim")
        out.append((claim.get("key", ""), claim.get("text", ""), verdict, rests))
    return out


def claims_table(inp: Inputs) -> str:
    rows = claims_rows(inp)
    if not rows:
        return "_No claims in the paper's values file._"
    return md_table(
        ["claim", "verdict", "rests on (cells: dataset, model ×seeds; rule)"],
        [
            [f"{text} (`{key}`)", f"**{verdict}**", rests.replace("|", "\\|")]
            for key, text, verdict, rests in rows
        ],
    )
