"""The report from a few synthetic result files: its tables hold the files' numbers, a cell with no
file is marked missing, the intervals are Student's t over seeds, and the figures are images."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest

from ctrlbox.analysis.experiment import load_experiment
from ctrlbox.analysis.records import RESULT_FORMAT

EXPERIMENT = """\
[budgets.cpu]
epochs = 2
steps_per_epoch = 3000
warmup_steps = 1000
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
seeds = [0, 1, 2]

[[grid]]
table = "noise"
dataset = "noisy"
models = ["dt", "dlstm", "bc"]
seeds = [0, 1, 2]
"""

# cell id -> (mean, final loss); dlstm on the noisy data at seed 2 is left out on purpose
MEANS = {
    "clean.dt.paper.s0": (0.9, 6e-4),
    "clean.dt.paper.s1": (1.1, 5e-4),
    "clean.dt.paper.s2": (0.7, 7e-4),
    "clean.dlstm.paper.s0": (2.1, 3e-4),
    "clean.dlstm.paper.s1": (2.4, 3e-4),
    "clean.dlstm.paper.s2": (2.3, 3e-4),
    "clean.bc.paper.s0": (5.98, 3e-3),
    "clean.bc.paper.s1": (5.97, 3e-3),
    "clean.bc.paper.s2": (5.99, 3e-3),
    "noisy.dt.paper.s0": (5.9, 0.25),
    "noisy.dt.paper.s1": (5.95, 0.25),
    "noisy.dt.paper.s2": (6.0, 0.25),
    "noisy.dlstm.paper.s0": (5.98, 0.25),
    "noisy.dlstm.paper.s1": (5.97, 0.25),
    "noisy.bc.paper.s0": (5.98, 0.25),
    "noisy.bc.paper.s1": (5.98, 0.25),
    "noisy.bc.paper.s2": (5.98, 0.25),
}


def write_result(
    folder: Path,
    exp,
    cell_id: str,
    mean: float,
    loss: float,
    precision: str = "fp32",
    budget: str = "cpu",
) -> None:
    cell = next(c for c in exp.cells if c.id == cell_id)
    epochs = exp.budget(budget).epochs
    curve = [
        {
            "epoch": e,
            "step": 3000 * e,
            "loss": loss * (3 - e),
            "return_mean": mean * e / epochs,
            "return_std": 0.01,
            "train_seconds": 600.0,
            "train_cpu_seconds": 590.0,
            "steps_per_second": 5.0,
            "loss_blocks": [loss * (3 - e)] * 30,
        }
        for e in range(1, epochs + 1)
    ]
    result = {
        "format": RESULT_FORMAT,
        "cell": cell.as_dict(),
        "budget": exp.budget(budget).as_dict(),
        "dataset": {"id": exp.datasets[cell.dataset].id, "sha256": "0" * 64},
        "returns": [mean - 0.01, mean + 0.01],
        "mean": mean,
        "std": 0.01,
        "train_seconds": 1200.0,
        "train_cpu_seconds": 1180.0,
        "eval_seconds": 30.0,
        "learning_curve": curve,
        "precision": precision,
        "code": {"git_commit": "abcdef1234567890", "torch": "2.13.0", "ctrlbox": "0.1.0"},
    }
    path = folder / (budget if precision == "fp32" else f"{budget}-{precision}") / f"{cell_id}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result))


PAPER = """\
[[expert]]
env = "furuta-stabilize"
model = "dt"
mean = 0.46

[[expert]]
env = "furuta-stabilize"
model = "data"
mean = 5.95
std = 0.02

[[dataset]]
env = "furuta-stabilize"
kind = "expert"
trajectories = 500
tq = 0.99
"""


def make_report(
    tmp_path, keep=lambda cell_id: True, bf16=(), extra="", extra_means=(), paper_values=PAPER
):
    """``extra``: more experiment text; ``extra_means``: (cell id, mean) of its cells, fp32."""
    from ctrlbox.analysis.report.build import build_report, read_inputs

    exp_path = tmp_path / "exp.toml"
    exp_path.write_text(EXPERIMENT + extra)
    exp = load_experiment(exp_path)
    results = tmp_path / "results"
    for cell_id, (mean, loss) in MEANS.items():
        if keep(cell_id):
            write_result(results, exp, cell_id, mean, loss)
    for cell_id, mean in bf16:  # (cell id, mean) trained in bf16
        write_result(results, exp, cell_id, mean, 0.25, "bf16")
    for cell_id, mean in extra_means:
        write_result(results, exp, cell_id, mean, 6e-4)
    (results / "datasets").mkdir(parents=True)
    for key, cells, beyond in (("clean", 402, 0.004), ("noisy", 574, 0.07), ("mid", 410, 0.01)):
        (results / "datasets" / f"{key}.json").write_text(
            json.dumps(
                {
                    "episodes": 500,
                    "return_mean": 5.98,
                    "return_std": 0.005,
                    "return_max": 5.99,
                    "state_std": [0.05, 0.01, 0.27, 0.17],
                    "occupied_cells": cells,
                    "step_change_ratio": {"clean": 0.02, "noisy": 1.12, "mid": 0.45}[key],
                    "fraction_beyond_1V": beyond,
                    "phase": [{"alpha": [3.0, 3.1, 3.14], "alpha_dot": [0.1, 0.0, -0.1]}],
                }
            )
        )
    paper = tmp_path / "paper.toml"
    paper.write_text(paper_values)
    path = build_report(read_inputs(exp, results, "cpu", paper), tmp_path / "report")
    return path.read_text(), tmp_path / "report"


@pytest.fixture
def report(tmp_path):
    return make_report(tmp_path)


def row_of(text: str, *needles: str) -> str:
    rows = [line for line in text.splitlines() if all(n in line for n in needles)]
    assert len(rows) == 1, (needles, rows)
    return rows[0]


def test_the_expert_table_holds_each_seed_the_paper_and_an_interval_over_seeds(report):
    text, _ = report
    row = row_of(text, "`clean`", "| DT |")
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[2] == "5.980"  # the data's return, from its statistics
    assert cells[3] == "5.95 ± 0.02"  # the paper's data return beside it
    assert cells[6] == "0.46"  # the paper's value beside ours
    assert cells[7:10] == ["0.900 ± 0.010", "1.100 ± 0.010", "0.700 ± 0.010"]
    # mean 0.9, sample std 0.2, t(0.975, 2) = 4.3027: half width 0.4968
    half = 4.302652729911275 * 0.2 / math.sqrt(3)
    assert cells[10] == f"0.900 [{0.9 - half:.3f}, {0.9 + half:.3f}]"
    assert cells[10] == "0.900 [0.403, 1.397]"
    assert cells[11] == "20"  # CPU minutes a cell (1180 s)


def test_a_cell_without_a_result_file_is_marked_missing(report):
    text, _ = report
    noise_row = row_of(text, "| 0.5 |", "`noisy`")
    assert "(2 of 3 seeds)" in noise_row  # DLSTM: seed 2 has no file
    # the release cells of the sweep are not in the experiment: not missing, just absent
    assert noise_row.count("—") >= 3
    # the noise-free row: every model present
    clean_row = row_of(text, "| 0 |", "`clean`")
    assert "missing" not in clean_row
    assert "402" in clean_row and "0.02" in clean_row


def test_the_conclusion_follows_from_the_numbers(report):
    text, _ = report
    conclusion = text.split("## Conclusion", 1)[1]
    assert "DT returns 0.900 and DLSTM 2.267" in conclusion
    assert "Both fall below 3.0" in conclusion
    assert "DT in 0 of 3 (0.900, 1.100, 0.700); DLSTM in 0 of 3 (2.100, 2.400, 2.300)" in conclusion
    assert "a matter of the seed" not in conclusion  # no DLSTM seed holds
    # per seed, not by the mean over seeds
    assert "DT holds on every seed at σ = 0.5 V" in conclusion
    assert "BC holds on every seed at σ = 0, 0.5 V" in conclusion
    assert "what decides the outcome is the data" in conclusion
    assert "1 of 17" not in conclusion  # 18 cells in the file, 17 files
    assert "1 of 18 cells are missing" in conclusion
    # DT's final loss 5e-4 (mean of 6e-4, 5e-4, 7e-4 at epoch 2 = loss × 1) against DLSTM's 3e-4
    assert "ratio 2.0" in conclusion and "still falls" in conclusion


def test_the_figures_are_images_of_the_stated_size(report):
    import matplotlib.image as mpimg

    text, out = report
    pngs = sorted(p.name for p in (out / "figures").glob("*.png"))
    assert {"learning_curves.png", "noise_sweep.png"} <= set(pngs)
    for name in pngs:
        assert f"(figures/{name})" in text
        image = mpimg.imread(out / "figures" / name)
        assert image.shape[0] > 200 and image.shape[1] > 300
        assert image.std() > 0.01  # not a blank canvas
    # what could not be drawn says why instead
    assert "Figure phase_portraits: missing" in text
    assert "Figure inference_time: missing" in text


def test_the_conclusion_claims_nothing_about_cells_that_are_missing(tmp_path):
    text, _ = make_report(tmp_path, keep=lambda cell_id: cell_id.startswith("noisy."))
    conclusion = text.split("## Conclusion", 1)[1]
    assert "DT holds on every seed at σ = 0.5 V (σ = 0 missing)" in conclusion
    assert "from σ" not in conclusion
    assert "decides the outcome" not in conclusion
    assert "the paper's comparison cannot be checked yet" in conclusion
    assert "10 of 18 cells are missing" in conclusion  # 8 noisy files (DLSTM s2 has none)


def test_a_cell_trained_only_in_bf16_is_shown_marked_and_one_in_both_in_the_default(tmp_path):
    from ctrlbox.analysis.results_table import BF16_MARK
    from ctrlbox.learned.train import DEFAULT_PRECISION

    pairs = [("clean.dlstm.paper.s2", 2.0), ("clean.bc.paper.s0", 5.97)]
    text, _ = make_report(tmp_path, keep=lambda c: c != "clean.dlstm.paper.s2", bf16=pairs)
    dlstm = [c.strip() for c in row_of(text, "`clean`", "| DLSTM |").strip("|").split("|")]
    assert dlstm[7:10] == ["2.100 ± 0.010", "2.400 ± 0.010", f"2.000 ± 0.010{BF16_MARK}"]
    assert dlstm[10].startswith("2.167 [") and dlstm[10].endswith(BF16_MARK)  # 3 of 3 seeds
    bc = [c.strip() for c in row_of(text, "`clean`", "| BC |").strip("|").split("|")]
    shown = "5.980 ± 0.010" if DEFAULT_PRECISION == "fp32" else f"5.970 ± 0.010{BF16_MARK}"
    assert bc[7] == shown
    # the cell trained in both precisions is in the bf16 table, fp32 first
    assert "| `clean.bc.paper.s0` | 5.9800 ± 0.0100 | 5.9700 ± 0.0100 |" in text
    n_bf16 = 1 + (DEFAULT_PRECISION == "bf16")
    assert f"{17 - n_bf16} cells in fp32, {n_bf16} in bf16" in text
    # a cell trained in bf16 only is counted under the precision table, not listed in it
    assert "| `clean.dlstm.paper.s2` |" not in text
    assert "1 further cells were trained in bf16 only" in text


def test_the_conclusion_says_where_the_target_return_moves_the_return(tmp_path):
    from ctrlbox.analysis.report.build import build_report, read_inputs

    make_report(tmp_path)  # writes the experiment and results
    probes = tmp_path / "results" / "cpu" / "probes"
    probes.mkdir(parents=True)
    sweeps = {  # (task, model): returns at targets 0.25, 0.5, 1.0 x best (best 6.0 / 5.2)
        ("stabilize", "dlstm"): (6.0, [5.98, 5.99, 5.99]),
        ("swingup", "dt"): (5.2, [0.4, 3.9, 5.1]),
    }
    for (task, model), (best, means) in sweeps.items():
        cell = {"id": f"x.{model}", "dataset": "x", "task": task, "model": model, "seed": 0}
        points = [
            {"target_return": f * best, "mean": m, "std": 0.0}
            for f, m in zip((0.25, 0.5, 1.0), means, strict=True)
        ]
        (probes / f"{task}.{model}.json").write_text(
            json.dumps({"cell": cell, "best_return": best, "rtg": points})
        )
    exp = load_experiment(tmp_path / "exp.toml")
    inputs = read_inputs(exp, tmp_path / "results", "cpu", tmp_path / "paper.toml")
    text = build_report(inputs, tmp_path / "report2").read_text()
    line = row_of(text, "Return-to-go conditioning")
    # spread 0.01 < 10 % of 6.0: no effect; spread 4.7 > 10 % of 5.2: follows, down to 0.40
    assert "no effect for DLSTM on Furuta stabilization (`x`) (seed 0: spread ≤ 0.010)" in line
    assert (
        "the target moves the return for DT on Furuta swing-up (`x`) (seed 0: the return "
        "spreads by up to 4.70, down to 0.40 at the lowest target)" in line
    )


def test_the_rig_table_holds_each_seed_an_interval_over_seeds_and_what_is_missing(tmp_path):
    from ctrlbox.analysis.records import RIG_FORMAT
    from ctrlbox.analysis.report.build import read_inputs
    from ctrlbox.analysis.report.tables import rig_table

    exp_path = tmp_path / "exp.toml"
    exp_path.write_text(
        EXPERIMENT
        + '\n[[rig]]\nrow = "DLSTM on the rig"\ncell = "noisy.dlstm.paper.s0"\nseeds = [0, 1, 2]\n'
    )
    exp = load_experiment(exp_path)
    rig = tmp_path / "results" / "rig"
    rig.mkdir(parents=True)
    common = {"format": RIG_FORMAT, "row": "DLSTM on the rig", "order": 0, "episodes": 2}
    # seed 0 as written before results carried their seed (it is in the cell id); seed 1 new
    (rig / "dlstm-on-the-rig.json").write_text(json.dumps({
        **common, "cell": "noisy.dlstm.paper.s0", "returns": [5.0, 5.2], "mean": 5.1,
        "std": 0.1, "deadline_misses": [1, 2], "missed_states": [0, 3], "command": "ctrlbox run x",
    }))  # fmt: skip
    (rig / "dlstm-on-the-rig.s1.json").write_text(json.dumps({
        **common, "cell": "noisy.dlstm.paper.s1", "seed": 1, "returns": [5.4, 5.6], "mean": 5.5,
        "std": 0.1, "deadline_misses": [0, 0], "missed_states": [0, 0], "command": "ctrlbox run y",
        "load_average": [2.5, 3.1],
    }))  # fmt: skip
    table = rig_table(read_inputs(exp, tmp_path / "results", "cpu"))
    row = row_of(table, "DLSTM on the rig")
    assert "s0: 5.100 ± 0.100; s1: 5.500 ± 0.100; s2: missing" in row
    # Student's t over the two seeds: 5.3 ± 12.706 * 0.2828 / sqrt(2)
    half = 12.7062 * math.sqrt(0.08) / math.sqrt(2)
    assert f"5.300 [{5.3 - half:.3f}, {5.3 + half:.3f}] (2 of 3 seeds)" in row
    assert "| 3 / 3 |" in row  # deadline misses / lost states, summed over the seeds present
    assert "| s0: —; s1: 2.8 |" in row  # the host's load, where the result recorded it
    assert "`ctrlbox run x`" in row


def test_one_dlstm_seed_that_holds_on_clean_data_is_told_apart_from_dt(tmp_path):
    text, _ = make_report(tmp_path, bf16=[("clean.dlstm.paper.s2", 5.95)])
    conclusion = text.split("## Conclusion", 1)[1]
    assert "DLSTM in 1 of 3 (2.100, 2.400, 5.950)" in conclusion
    assert "DT falls on every seed (best 1.100) where DLSTM holds on 1" in conclusion
    assert "spread from 2.100 to 5.950" in conclusion and "a matter of the seed" in conclusion
    assert "Both fall below" not in conclusion  # DLSTM's mean, 3.483, is not below 3.0


def test_data_where_dlstm_holds_and_dt_falls_are_named(tmp_path):
    falls = [(f"noisy.dt.paper.s{i}", m) for i, m in enumerate((1.0, 1.1, 0.9))]
    text, _ = make_report(tmp_path, bf16=falls)
    conclusion = text.split("## Conclusion", 1)[1]
    assert (
        "DLSTM is ahead of DT (rule: Welch p < 0.05 and more seeds holding) at σ = 0.5 V (DT "
        "falls on 3 of 3 seeds (1.000, 1.100, 0.900); DLSTM holds on 2 of 2 seeds (5.980, "
        "5.970); Welch p = "
    ) in conclusion
    assert "architecture matters too" in conclusion
    # the answer: DLSTM ahead at σ 0.5 only (at σ 0 DLSTM is higher, Welch significant, but no
    # seed of either holds: not counted); fitting (loss ratio 2) is ruled out, the cap is not
    # measured (no release cell)
    answer = text.split("## Answer", 1)[1].split("## The paper's claims", 1)[0]
    stab = row_of(answer, "Furuta stabilization", "does the transformer matter?")
    assert "σ = 0 V: not separated" in stab and "no more seeds hold: not counted" in stab
    assert "DLSTM is ahead at σ = 0.5 V, DT nowhere" in stab
    assert "at the `cpu` budget, 6,000 steps" in stab
    ruled = row_of(answer, "ruled out as the cause of DT's fall")
    assert "a failure to fit the data (final training loss DT/DLSTM 2.0" in ruled
    assert "cap" not in ruled
    assert "these rules keep it" in row_of(answer, "the earlier rule")


def test_no_split_is_claimed_where_both_hold(report):
    text, _ = report
    assert "DLSTM holds and DT falls" not in text.split("## Conclusion", 1)[1]
    answer = text.split("## Answer", 1)[1].split("## The paper's claims", 1)[0]
    assert "DLSTM ahead" not in answer and "DT ahead" not in answer
    assert "the earlier rule (means over seeds, cells without model options only) gave no " in (
        answer
    )


TIMESTEP_AND_RELEASE = """
[[grid]]
table = "expert"
dataset = "clean"
models = ["dt"]
compat = ["release"]

[[grid]]
table = "timestep"
dataset = "clean"
models = ["dt"]
model_options = { timestep_init = 0.02 }
seeds = [0, 1]

[[grid]]
table = "timestep"
dataset = "clean"
models = ["dt"]
model_options = { timestep_init = "none" }
"""


@pytest.mark.parametrize(("small_init", "decides"), [(5.9, True), (1.2, False)])
def test_the_conclusion_weighs_the_cap_and_the_timestep_embedding(tmp_path, small_init, decides):
    paper = PAPER + '\n[[expert]]\nenv = "furuta-stabilize"\nmodel = "dlstm"\nmean = 5.93\n'
    means = [
        ("clean.dt.release.s0", 0.5),
        ("clean.dt-timestep_init=0.02.paper.s0", small_init),  # s1 left out
        ("clean.dt-timestep_init=none.paper.s0", 1.0),
    ]
    text, _ = make_report(
        tmp_path, extra=TIMESTEP_AND_RELEASE, extra_means=means, paper_values=paper
    )
    conclusion = text.split("## Conclusion", 1)[1]
    # DT over seeds (0.9, 1.1, 0.7) = 0.9 without the cap, 0.5 with it; the paper's gap 5.47
    # seed against seed: release s0 0.5 against paper s0 0.9 (not against the 3-seed mean)
    assert "σ = 0: -0.400 (seed 0 against seed 0)" in conclusion
    assert "the cap moves DT's return by -0.400, 7% of the paper's DLSTM-DT gap" in conclusion
    assert "Without the cap DT falls as well (falls on 3 of 3 seeds (0.900, 1.100, 0.700)" in (
        conclusion
    )
    assert "the cap alone does not explain DT's failure" in conclusion
    line = (
        f"DT's timestep embedding at σ = 0 V: N(0, 1) 0.900 over 3 seed(s), 0.02 {small_init:.3f}"
    )
    assert line + " over 1, none 1.000 over 1: " in conclusion
    assert ("the timestep embedding decides whether DT holds here (0.02)" in conclusion) is decides
    assert ("no option of the embedding changes whether DT holds" in conclusion) is not decides
    assert "The timestep-embedding cells are incomplete (`clean`: timestep 0.02)." in conclusion


def test_an_option_that_lifts_dt_off_the_floor_is_said_even_where_it_does_not_hold(tmp_path):
    # DT with N(0, 1) falls on every seed (0.9, 1.1, 0.7); with 0.02 it returns 4.2 and 4.4:
    # short of holding (5.5), off the fall (3.0) on every seed, significantly higher. The
    # conclusion must not call that "no change".
    means = [
        ("clean.dt.release.s0", 0.5),
        ("clean.dt-timestep_init=0.02.paper.s0", 4.2),
        ("clean.dt-timestep_init=0.02.paper.s1", 4.4),
        ("clean.dt-timestep_init=none.paper.s0", 1.0),
    ]
    text, _ = make_report(tmp_path, extra=TIMESTEP_AND_RELEASE, extra_means=means)
    conclusion = text.split("## Conclusion", 1)[1]
    line = next(x for x in conclusion.splitlines() if "DT's timestep embedding at σ = 0 V" in x)
    assert "no option of the embedding changes whether DT holds" not in line
    assert "no option makes DT hold, but with 0.02 it no longer falls on any seed" in line
    assert "neither holds nor falls on 2 of 2 seeds (4.200, 4.400), Welch p = " in line
    assert "none" not in line.split("but", 1)[1]  # none (1.0, one seed) lifts nothing


MID = """
[datasets.mid]
id = "ctrlbox/stabilize/mid-v0"
task = "stabilize"
behavior = "lqr"
options = { action_noise = 0.05 }

[[grid]]
table = "noise"
dataset = "mid"
models = ["dt", "dlstm"]
"""


def test_the_answer_says_where_it_moves_the_earlier_rule(tmp_path):
    # σ 0.05: one seed each, DLSTM 5.98 and DT 1.0: the earlier rule (means) named it; one seed a
    # side cannot be tested, so the new rules do not separate the two there
    means = [("mid.dt.paper.s0", 1.0), ("mid.dlstm.paper.s0", 5.98)]
    text, _ = make_report(tmp_path, extra=MID, extra_means=means)
    answer = text.split("## Answer", 1)[1].split("## The paper's claims", 1)[0]
    stab = row_of(answer, "Furuta stabilization", "does the transformer matter?")
    assert "σ = 0.05 V: not separated" in stab
    assert "no Welch test: fewer than 2 seeds on a side" in stab
    earlier = row_of(answer, "the earlier rule")
    assert "answered that DLSTM holds where DT falls at σ = 0.05 V" in earlier
    assert "move it: σ = 0.05 V dropped (per seed and by Welch's test" in earlier
    data = row_of(answer, "Furuta stabilization", "does the data matter?")
    assert "grows from 402 at σ = 0 to 574 at 0.5 V" in data


def _cells(row: str) -> list[str]:
    """A Markdown row's cells; an escaped bar (\\|) is part of its cell."""
    return [c.strip() for c in re.split(r"(?<!\\)\|", row.strip().strip("|"))]


def test_the_dataset_table_sets_the_papers_trajectories_and_tq_beside_ours(report):
    text, _ = report
    header = _cells(row_of(text, "| key |", "TQ"))
    clean = _cells(row_of(text, "| `clean` |", "expert"))
    row = dict(zip(header, clean, strict=True))
    assert row["TQ"] == f"{5.98 / 5.99:.2f}"  # mean return over the best, as the paper defines it
    assert (row["paper's trajectories"], row["paper's TQ"]) == ("500", "0.99")
    noisy = _cells(row_of(text, "| `noisy` |", "expert"))
    noisy_row = dict(zip(header, noisy, strict=True))  # our own noise: no paper counterpart
    assert (noisy_row["paper's trajectories"], noisy_row["paper's TQ"]) == ("—", "—")


def test_the_report_reads_the_papers_values_the_repository_ships(tmp_path):
    """Without a paper file named, the report reads analysis/paper_values.toml: the paper's DT on
    Furuta stabilization (Table 1: 0.46 ± 0.03) stands beside ours, and its claims get a table.
    (Once, after the report moved into its own package, the default pointed beside the moved
    module, found no file there and printed every paper column as —.)"""
    from ctrlbox.analysis.report.build import build_report, read_inputs
    from ctrlbox.analysis.results_table import PAPER_VALUES

    assert PAPER_VALUES.is_file(), PAPER_VALUES
    exp_path = tmp_path / "exp.toml"
    exp_path.write_text(EXPERIMENT)
    exp = load_experiment(exp_path)
    results = tmp_path / "results"
    for cell_id, (mean, loss) in MEANS.items():
        write_result(results, exp, cell_id, mean, loss)
    inputs = read_inputs(exp, results, "cpu")
    assert not inputs.damaged, inputs.damaged
    text = build_report(inputs, tmp_path / "report").read_text()
    row = row_of(text, "| `clean` |", "| DT |")
    assert "| 0.46 ± 0.03 |" in row, row
    # TQ from the paper's own data returns against the TQ it prints (independent numbers of the
    # paper): Table 1's Furuta swing-up expert 2.93 -> 0.49, as the appendix prints
    assert "give the TQ it prints for 4 of its 6 datasets" in text
    assert "Furuta swing-up expert 2.93 → 0.49 (printed 0.49)" in text
    claims = text.split("## The paper's claims", 1)[1].split("\n## ", 1)[0]
    assert "No claims" not in claims
    assert "DT fails Furuta stabilization" in claims and "| **" in claims


def test_a_cell_at_the_paper_budget_stands_beside_the_same_cell_at_cpu(tmp_path):
    """A DT seed trained for 40 epochs: the budget table shows it beside the three `cpu` seeds,
    with the epoch where it did best, and its learning curve is drawn with theirs."""
    from ctrlbox.analysis.report.build import build_report, read_inputs

    paper_budget = (
        "\n[budgets.paper]\nepochs = 40\nsteps_per_epoch = 3000\nwarmup_steps = 10000\n"
        "eval_episodes = 30\n"
    )
    text, out = make_report(tmp_path, extra=paper_budget)
    assert "_No cell has a result at a budget of more steps than `cpu` yet._" in text
    exp = load_experiment(tmp_path / "exp.toml")
    results = tmp_path / "results"
    # mean 4.0 at the end; write_result's curve rises linearly: best at the last epoch
    write_result(results, exp, "clean.dt.paper.s0", 4.0, 6e-4, budget="paper")
    paper = tmp_path / "paper.toml"
    text = build_report(read_inputs(exp, results, "cpu", paper), out).read_text()
    section = text.split("## The budget: more training steps", 1)[1].split("\n## ", 1)[0]
    assert "`paper`: 40 epochs of 3,000 steps, warm-up 10,000" in section
    cpu_row = row_of(section, "`clean`", "| DT |", "`cpu` (6,000 steps)")
    assert "| 0.900 ± 0.010 | 1.100 ± 0.010 | 0.700 ± 0.010 |" in cpu_row
    long_row = row_of(section, "`clean`", "| DT |", "`paper` (120,000 steps)")
    assert "| 4.000 ± 0.010 | missing | missing |" in long_row
    assert "4.000 (1 of 3 seeds)" in long_row and "4.000 (step 120,000)" in long_row
    assert (out / "figures" / "budget_curves.png").stat().st_size > 1000
    assert "budget_curves.png" in section
