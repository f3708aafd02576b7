"""The report's rules on synthetic result sets: Welch's test over seeds and its "not significant",
effects paired seed against seed, per-seed hold/fall counts, the answer reading DT's timestep
cells, environments not measured, the claims' verdicts, the budget question and the marks of
results made from uncommitted code."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import pytest

from ctrlbox.analysis.experiment import load_experiment
from ctrlbox.analysis.records import RESULT_FORMAT

EXPERIMENT = """\
[budgets.cpu]
epochs = 2
steps_per_epoch = 3000
warmup_steps = 1000
eval_episodes = 30

[budgets.paper]
epochs = 40
steps_per_epoch = 3000
warmup_steps = 10000
eval_episodes = 30

[datasets.clean]
id = "ctrlbox/stabilize/clean-v0"
task = "stabilize"
behavior = "lqr"

[datasets.noisy]
id = "ctrlbox/stabilize/noisy-v0"
task = "stabilize"
behavior = "lqr"
options = { action_noise = 0.5 }

[[grid]]
table = "expert"
dataset = "clean"
models = ["dt", "dlstm", "bc"]
compat = ["paper", "release"]
seeds = [0, 1, 2]

[[grid]]
table = "noise"
dataset = "noisy"
models = ["dt", "dlstm", "bc"]
seeds = [0, 1, 2]

[[grid]]
table = "timestep"
dataset = "clean"
models = ["dt"]
model_options = { timestep_init = "none" }
seeds = [0, 1, 2]
"""

PAPER = """\
[[expert]]
env = "furuta-stabilize"
model = "dt"
mean = 0.46

[[expert]]
env = "furuta-stabilize"
model = "dlstm"
mean = 5.93

[[claims]]
key = "dt-fails-stabilize"
text = "DT fails Furuta stabilization."

[[claims]]
key = "dlstm-matches-dt"
text = "DLSTM matches or beats DT in every environment."

[[claims]]
key = "framework-not-transformer"
text = "The framing, not the transformer."

[[claims]]
key = "dlstm-faster"
text = "DLSTM infers faster than DT."
"""

# DT falls on every clean seed, DLSTM holds on every one; both hold on the noisy data
BASE = {
    "clean.dt.paper": (0.9, 1.1, 0.7),
    "clean.dlstm.paper": (5.98, 5.97, 5.99),
    "clean.bc.paper": (5.98, 5.98, 5.48),
    "clean.dt.release": (0.95, 0.8, 0.75),
    "noisy.dt.paper": (5.98, 5.97, 5.99),
    "noisy.dlstm.paper": (5.98, 5.99, 5.97),
    "noisy.bc.paper": (5.98, 5.98, 5.98),
}


def write_result(folder: Path, exp, cell_id: str, mean: float, commit="abc123", **extra) -> None:
    cell = next(c for c in exp.cells if c.id == cell_id)
    curve = [
        {"epoch": e, "step": 3000 * e, "loss": 1e-3, "return_mean": mean, "return_std": 0.01}
        for e in (1, 2)
    ]
    result = {
        "format": RESULT_FORMAT,
        "cell": cell.as_dict(),
        "budget": exp.budget("cpu").as_dict(),
        "dataset": {"id": exp.datasets[cell.dataset].id, "sha256": "0" * 64},
        "returns": [mean],
        "mean": mean,
        "std": 0.01,
        "train_seconds": 10.0,
        "train_cpu_seconds": 10.0,
        "learning_curve": curve,
        "code": {"git_commit": commit},
        **extra,
    }
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{cell_id}.json").write_text(json.dumps(result))


def make(
    tmp_path,
    cells=None,
    extra_cells=(),
    budget_paper=(),
    dirty=(),
    allow_dirty=(),
    experiment=EXPERIMENT,
):
    """Write the cells (group id -> per-seed means), build the report; its text and Inputs."""
    from ctrlbox.analysis.report.build import build_report, read_inputs

    (tmp_path / "exp.toml").write_text(experiment)
    exp = load_experiment(tmp_path / "exp.toml")
    results = tmp_path / "results"
    groups = dict(BASE if cells is None else cells)
    groups.update(dict(extra_cells))
    for group, means in groups.items():
        for seed, mean in enumerate(means):
            cell_id = f"{group}.s{seed}"
            extra = {"allow_dirty": True} if cell_id in allow_dirty else {}
            commit = "abc123def456789+dirty" if cell_id in dirty else "abc123def4567890"
            write_result(results / "cpu", exp, cell_id, mean, commit, **extra)
    for group, means in budget_paper:
        for seed, mean in enumerate(means):
            write_result(results / "paper", exp, f"{group}.s{seed}", mean)
    (tmp_path / "paper.toml").write_text(PAPER)
    inp = read_inputs(exp, results, "cpu", tmp_path / "paper.toml")
    text = build_report(inp, tmp_path / "report").read_text()
    return text, inp


def section(text: str, head: str) -> str:
    return text.split(f"## {head}", 1)[1].split("\n## ", 1)[0]


def line_of(text: str, *needles: str) -> str:
    rows = [line for line in text.splitlines() if all(n in line for n in needles)]
    assert len(rows) == 1, (needles, rows)
    return rows[0]


# ---------------------------------------------------------------------- the statistics


def test_welch_is_scipys_unequal_variance_test_and_says_not_significant():
    from scipy import stats as st

    from ctrlbox.analysis.report.stats import welch

    dlstm, dt = [2.707, 4.508, 5.987], [0.723, 0.883, 0.956]
    w = welch(dlstm, dt)
    # Welch–Satterthwaite by hand
    va, vb = st.tvar(dlstm) / 3, st.tvar(dt) / 3
    t = (sum(dlstm) / 3 - sum(dt) / 3) / math.sqrt(va + vb)
    df = (va + vb) ** 2 / (va**2 / 2 + vb**2 / 2)
    assert w.t == pytest.approx(t) and w.p == pytest.approx(2 * st.t.sf(abs(t), df))
    assert 0.05 < w.p < 0.07  # the σ = 0 audit finding: p ≈ 0.06
    assert w.text() == f"Welch p = {w.p:.3f}, not significant" and not w.significant
    assert welch([1.0], [2.0, 3.0]).text() == "no Welch test: fewer than 2 seeds on a side"
    assert welch([1.0, 1.1, 1.2], [5.0, 5.1, 5.2]).significant


def test_an_effect_is_paired_seed_against_seed():
    from ctrlbox.analysis.report.stats import paired

    release = {0: 0.741, 1: 0.673, 2: 0.678}
    paper = {0: 0.723, 1: 0.883, 2: 0.956}
    assert paired({0: 0.741}, paper).text() == "+0.018 (seed 0 against seed 0)"
    d = paired(release, paper)
    assert d.mean == pytest.approx((0.018 - 0.210 - 0.278) / 3)
    assert d.text() == (
        "-0.157, mean over seeds 0, 1, 2 paired seed against seed (from -0.278 to +0.018)"
    )
    assert paired({3: 1.0}, paper) is None  # no seed in both: no effect, not a 3-seed mean


def test_seed_counts_use_the_hold_and_fall_thresholds():
    from ctrlbox.analysis.report.stats import seed_state, seed_text

    assert seed_text({0: 5.987, 1: 5.988, 2: 5.480}) == (
        "holds on 2, neither on 1 of 3 seeds (5.987, 5.988, 5.480)"
    )
    assert seed_state({0: 3.448, 1: 2.136, 2: 2.455}) == "mixed"  # 3.448 is above the fall line
    assert seed_text({0: 3.448, 1: 2.136, 2: 2.455}).startswith("falls on 2, neither on 1 of 3")
    assert seed_state({0: 0.9, 1: 1.1}) == "falls" and seed_state({}) == "none"


# ---------------------------------------------------------------------- the answer


@pytest.mark.parametrize(
    ("none_means", "changes"), [((5.98, 5.97, 5.99), True), ((1.0, 1.2, 0.8), False)]
)
def test_a_holding_timestep_free_dt_changes_the_answer_and_a_falling_one_keeps_it(
    tmp_path, none_means, changes
):
    text, _ = make(tmp_path, extra_cells=[("clean.dt-timestep_init=none.paper", none_means)])
    answer = section(text, "Answer")
    stab = line_of(answer, "Furuta stabilization", "does the transformer matter?")
    assert "at the `cpu` budget, 6,000 steps" in stab
    assert "σ = 0 V: DLSTM ahead" in stab
    explained = "DT's failure is its timestep embedding, not the transformer" in stab
    assert explained is changes
    assert ("The transformer is not crucial here" in stab) is not changes
    timestep = line_of(answer, "does DT's timestep embedding matter?")
    assert ("the DT-DLSTM gap here is DT's timestep embedding" in timestep) is changes
    assert ("DLSTM stays ahead of it" in timestep) is not changes
    overall = line_of(answer, "**Overall")
    assert ("DT's failures are its timestep embedding" in overall) is changes
    assert (
        "Not separated (Welch p ≥ 0.05, or no more seeds holding): Furuta stabilization (σ = 0.5"
        in (overall)
    )
    # the earlier rule saw only cells without model options: the answer says where it moved
    earlier = line_of(answer, "the earlier rule")
    assert ("σ = 0 V dropped (a timestep option of DT (none) holds there)" in earlier) is changes
    assert ("these rules keep it" in earlier) is not changes
    claim = line_of(section(text, "The paper's claims"), "framework-not-transformer")
    assert ("**not reproduced**" if changes else "**reproduced**") in claim


def test_a_timestep_free_dt_between_the_thresholds_is_called_undecided_not_unmeasured(tmp_path):
    # DLSTM holds and DT falls on the clean data (σ = 0); DT without its timestep embedding holds
    # on two seeds of three and is not separated from DLSTM: measured, but not decided.
    text, _ = make(
        tmp_path, extra_cells=[("clean.dt-timestep_init=none.paper", (5.530, 4.382, 5.685))]
    )
    answer = section(text, "Answer")
    stab = line_of(answer, "Furuta stabilization", "does the transformer matter?")
    assert "σ = 0 V: DLSTM ahead" in stab
    assert "not measured at σ = 0 V" not in stab
    assert (
        "at σ = 0 V DT with timestep none is no longer behind DLSTM by the rules but does not "
        "hold on every seed: whether the transformer or DT's timestep embedding makes the gap "
        "there is not decided at these seeds" in stab
    )
    assert "DT's failure is its timestep embedding" not in stab
    overall = line_of(answer, "**Overall")
    assert (
        "Not decided, where DT without its original timestep embedding is no longer behind "
        "DLSTM but does not hold on every seed: Furuta stabilization (σ = 0 V)." in overall
    )
    earlier = line_of(answer, "the earlier rule")
    assert "σ = 0 V no longer decided (DT with timestep none is not separated from DLSTM" in (
        earlier
    )
    claim = line_of(section(text, "The paper's claims"), "framework-not-transformer")
    assert "**not measured**" in claim
    assert "σ = 0 V: DT with timestep none not separated from DLSTM, not holding on every" in claim


def test_one_seed_of_a_falling_timestep_option_decides_no_claim(tmp_path):
    """A timestep option with a single seed (no test against DLSTM's three) is reported, but the
    claim that the sequence model explains the gap stays not measured."""
    text, _ = make(tmp_path, extra_cells=[("clean.dt-timestep_init=none.paper", (4.0,))])
    timestep = line_of(section(text, "Answer"), "does DT's timestep embedding matter?")
    assert "not separated from DLSTM" in timestep and "DLSTM stays ahead of it" not in timestep
    claim = line_of(section(text, "The paper's claims"), "framework-not-transformer")
    assert "**not measured**" in claim


def test_without_timestep_cells_the_answer_says_not_measured(tmp_path):
    text, _ = make(tmp_path)
    answer = section(text, "Answer")
    assert "whether DT's timestep embedding accounts for the gap is not measured at σ = 0 V" in (
        answer
    )
    assert "does DT's timestep embedding matter? Not measured (no results yet: σ = 0 V: " in answer
    claim = line_of(section(text, "The paper's claims"), "framework-not-transformer")
    assert "**not measured**" in claim


def test_environments_without_cells_are_not_measured_in_the_answer_and_the_claims(tmp_path):
    text, _ = make(tmp_path)
    answer = section(text, "Answer")
    for env in ("Furuta swing-up", "Pendulum-v1 (swing-up)", "InvertedPendulum-v5"):
        assert "not measured (no cells in the experiment)" in line_of(answer, f"- {env}")
    overall = line_of(answer, "**Overall")
    assert "Measured: Furuta stabilization." in overall and "Not measured: Furuta swing-up" in (
        overall
    )
    claims = section(text, "The paper's claims")
    matches = line_of(claims, "dlstm-matches-dt")
    assert "**reproduced only under stated conditions**" in matches  # one environment measured
    assert "`clean` DLSTM ×3 against DT ×3: DLSTM ahead (Welch p = " in matches
    assert "not measured: Furuta swing-up, Pendulum-v1" in matches
    # DT falls on every seed of the noise-free data, holds on every seed of the noisy ones
    fails = line_of(claims, "dt-fails-stabilize")
    assert "**reproduced only under stated conditions**" in fails
    assert "DT holds on every seed at σ = 0.5 V" in fails
    assert "**not measured**" in line_of(claims, "dlstm-faster")  # no latency file


PPO_DATA = """
[datasets.ppo]
id = "ctrlbox/stabilize/ppo-v0"
task = "stabilize"
behavior = "ppo"

[[grid]]
table = "expert"
dataset = "ppo"
models = ["dt"]
seeds = [0, 1, 2]
"""


@pytest.mark.parametrize(
    ("ppo_dt", "verdict", "said"),
    [
        ((5.9, 5.95, 5.97), "reproduced only under stated conditions", "holds on 3 of 3 seeds"),
        ((0.8, 1.0, 0.9), "reproduced", "falls on 3 of 3 seeds"),
    ],
)
def test_dt_fails_reads_the_ppo_experts_data(tmp_path, ppo_dt, verdict, said):
    # DT falls on every seed of the LQR's noise-free data; no noisy data in this grid. On the
    # data of the paper's own behaviour policy (PPO) a holding DT makes the claim conditional,
    # a falling one leaves it reproduced.
    cells = {k: v for k, v in BASE.items() if k.startswith("clean.")}
    experiment = EXPERIMENT.split('[[grid]]\ntable = "noise"')[0] + PPO_DATA  # no noisy data
    text, _ = make(tmp_path, cells={**cells, "ppo.dt.paper": ppo_dt}, experiment=experiment)
    fails = line_of(section(text, "The paper's claims"), "dt-fails-stabilize")
    assert f"**{verdict}**" in fails
    assert "DT falls on 3 of 3 seeds" in fails and "on the LQR's noise-free data" in fails
    assert f"DT {said}" in fails and "on the PPO expert's data (`ppo`)" in fails
    assert "`ppo` DT ×3" in fails


INTENDED = """
[datasets.intended]
id = "ctrlbox/stabilize/intended-v0"
task = "stabilize"
behavior = "lqr"
options = { action_noise = 0.5, action_labels = "intended" }

[[grid]]
table = "labels"
dataset = "intended"
models = ["dt", "bc"]
seeds = [0, 1, 2]
"""


def test_the_label_contrast_waits_for_its_seeds_and_skips_models_that_hold_without_noise(
    tmp_path,
):
    # DT falls on the clean data and holds on the noisy; BC holds on both (BASE).
    cells = {**BASE, "intended.dt.paper": (5.98, 5.97, 5.99), "intended.bc.paper": (5.98,)}
    text, _ = make(tmp_path, cells=cells, experiment=EXPERIMENT + INTENDED)
    data = line_of(section(text, "Answer"), "Furuta stabilization", "does the data matter?")
    assert "DT with intended labels holds on 3 of 3 seeds" in data
    assert "label noise is not needed, the states' spread suffices" in data
    assert "BC with intended labels holds on 1 of 1 seeds" in data
    assert "not decided yet (1 of 3 seeds)" in data
    cells["intended.bc.paper"] = (5.98, 5.98, 5.97)
    (tmp_path / "all").mkdir()
    text, _ = make(tmp_path / "all", cells=cells, experiment=EXPERIMENT + INTENDED)
    data = line_of(section(text, "Answer"), "Furuta stabilization", "does the data matter?")
    assert "not informative: it holds on the noise-free data too" not in data  # BC: mixed at 0
    cells["clean.bc.paper"] = (5.98, 5.98, 5.98)
    (tmp_path / "holds").mkdir()
    text, _ = make(tmp_path / "holds", cells=cells, experiment=EXPERIMENT + INTENDED)
    data = line_of(section(text, "Answer"), "Furuta stabilization", "does the data matter?")
    assert "not informative: it holds on the noise-free data too" in data


def test_the_data_and_the_budget_questions(tmp_path):
    text, _ = make(tmp_path)
    answer = section(text, "Answer")
    data = line_of(answer, "Furuta stabilization", "does the data matter?")
    assert "DT holds on every seed at 0.5 V, falls on every seed at 0 V" in data
    assert "the data decide" in data
    assert "BC holds on every seed at 0.5 V, mixed at 0 V (holds on 2, neither on 1" in data
    budget = line_of(answer, "Furuta stabilization", "does the budget matter?")
    assert "Not measured: no cell of these data has a result at the `paper` (120,000" in budget


def test_a_longer_budgets_results_answer_the_budget_question(tmp_path):
    text, inp = make(tmp_path, budget_paper=[("clean.dt.paper", (5.9, 5.95, 5.97))])
    assert set(inp.other_budgets) == {"paper"}
    budget = line_of(section(text, "Answer"), "Furuta stabilization", "does the budget matter?")
    assert "`clean` DT paper: 5.940 over 3 seed(s) at `paper` (120,000 steps) against 0.900" in (
        budget
    )
    assert "Welch p = " in budget and "not significant" not in budget


def test_the_cap_is_paired_by_seed_and_called_within_seed_noise(tmp_path):
    text, _ = make(tmp_path)
    conclusion = section(text, "Conclusion")
    cap = line_of(conclusion, "The ±1 V cap of the released DT")
    # release (0.95, 0.8, 0.75) against paper (0.9, 1.1, 0.7), seed against seed
    assert "σ = 0: -0.067, mean over seeds 0, 1, 2 paired seed against seed" in cap
    assert "(from -0.300 to +0.050)" in cap
    assert "not significant: the cap's effect is within seed noise" in cap


def test_a_non_significant_direction_is_said_to_be_not_shown(tmp_path):
    cells = dict(BASE)
    cells["clean.dlstm.paper"] = (2.707, 4.508, 5.987)
    cells["clean.dt.paper"] = (0.723, 0.883, 0.956)
    text, _ = make(tmp_path, cells=cells)
    conclusion = section(text, "Conclusion")
    assert "the direction of the paper's result is suggested, not shown (Welch p = 0.06" in (
        conclusion
    )
    assert "not significant" in conclusion
    stab = line_of(section(text, "Answer"), "Furuta stabilization", "does the transformer")
    assert "σ = 0 V: not separated" in stab and "not significant" in stab


# ---------------------------------------------------------------------- claims and provenance


def _fake(latency=(), probes=None):
    return SimpleNamespace(latency=list(latency), probes=probes or {}, results_dir=Path("r"))


def test_the_inference_claim_reads_every_runtime():
    from ctrlbox.analysis.report.claims import CONDITIONAL, REPRODUCED, claim_dlstm_faster

    rows = [
        {"model": "dt", "runtime": "torch", "p50_ms": 3.18},
        {"model": "dlstm", "runtime": "torch", "p50_ms": 2.77},
        {"model": "dt", "runtime": "onnx", "p50_ms": 1.35},
        {"model": "dlstm", "runtime": "onnx", "p50_ms": 1.57},
    ]
    verdict, rests = claim_dlstm_faster(_fake(rows))
    assert verdict == CONDITIONAL and "torch: DT 3.18 ms, DLSTM 2.77 ms p50 (DT/DLSTM 1.15x)" in (
        rests
    )
    verdict, _ = claim_dlstm_faster(_fake(rows[:2]))
    assert verdict == REPRODUCED


def test_the_rtg_claim_follows_the_probes():
    from ctrlbox.analysis.report.claims import CONDITIONAL, NOT_MEASURED, REPRODUCED, claim_rtg

    def probe(dataset, model, means):
        cell = {"dataset": dataset, "model": model, "task": "stabilize", "seed": 0}
        pts = [{"target_return": t, "mean": m} for t, m in zip((1.5, 3.0, 6.0), means, strict=True)]
        return {"cell": cell, "best_return": 6.0, "rtg": pts}

    flat = {"a": probe("x", "dt", [5.0, 5.1, 5.05])}
    assert claim_rtg(_fake(probes=flat))[0] == REPRODUCED
    moved = {**flat, "b": probe("y", "dlstm", [0.5, 3.0, 5.9])}
    verdict, rests = claim_rtg(_fake(probes=moved))
    assert verdict == CONDITIONAL and "the target moves the return for `y` DLSTM" in rests
    assert claim_rtg(_fake())[0] == NOT_MEASURED


def test_results_from_uncommitted_code_are_marked_and_listed(tmp_path):
    from ctrlbox.analysis.results_table import DIRTY_MARK

    text, _ = make(tmp_path, dirty={"clean.dt.paper.s1"}, allow_dirty={"noisy.bc.paper.s2"})
    row = line_of(text, "| Furuta stabilization |", "| DT |", "| paper |")
    assert f"1.100 ± 0.010{DIRTY_MARK}" in row and f"0.900 ± 0.010{DIRTY_MARK}" not in row
    prov = section(text, "Provenance")
    assert "`abc123def456789+dirty`: 1" in prov  # in full, the suffix kept
    assert "`abc123def4567890`: 20" in prov
    assert "2 of 21 results were made from code with uncommitted changes" in prov
    assert "`clean.dt.paper.s1`, `noisy.bc.paper.s2`" in prov
    noise_row = line_of(text, "| 0.5 |", "`noisy`")
    assert DIRTY_MARK.strip() in noise_row  # over seeds: BC has a seed from uncommitted code
    assert "2 cells from uncommitted code" in text


def test_the_transformer_question_reads_the_ppo_experts_data_too(tmp_path):
    """On the PPO expert's data (the paper's behaviour policy), DLSTM holding on every seed where
    DT falls on every seed is a second place where DLSTM is ahead, named in the stabilization
    answer and the overall one; without DLSTM cells there the question skips those data."""
    cells = {k: v for k, v in BASE.items() if k.startswith("clean.")}
    experiment = EXPERIMENT.split('[[grid]]\ntable = "noise"')[0] + PPO_DATA.replace(
        'models = ["dt"]', 'models = ["dt", "dlstm"]'
    )
    ppo = {"ppo.dt.paper": (0.8, 1.0, 0.9), "ppo.dlstm.paper": (5.98, 5.97, 5.99)}
    text, _ = make(tmp_path, cells={**cells, **ppo}, experiment=experiment)
    answer = section(text, "Answer")
    line = line_of(answer, "Furuta stabilization", "does the transformer matter?")
    assert "`ppo` (PPO's data): DLSTM ahead (DLSTM holds on 3 of 3 seeds" in line
    assert "DT falls on 3 of 3 seeds (0.800, 1.000, 0.900)" in line
    assert (
        "DLSTM is ahead at" in line and "`ppo` (PPO's data)" in line.split("DLSTM is ahead at")[1]
    )
    overall = line_of(answer, "**Overall")
    assert "`ppo` (PPO's data)" in overall
    (tmp_path / "b").mkdir()
    text, _ = make(tmp_path / "b", cells={**cells, "ppo.dt.paper": (0.8, 1.0, 0.9)},
                   experiment=experiment)  # fmt: skip
    line = line_of(section(text, "Answer"), "Furuta stabilization", "does the transformer matter?")
    assert "`ppo`" not in line
