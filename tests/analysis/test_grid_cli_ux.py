"""What the grid commands say and exit with where there is little or nothing to do: --only
repeated selects what any of its patterns does; probe and rig with nothing they can do exit 1
naming the command that makes what is missing. Nothing here trains."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

from clitools import ctrlbox

from ctrlbox.analysis.experiment import load_experiment

TINY = "model_options = { hidden = 16, n_layer = 1, K = 4 }"
BC = "tiny.bc-K=4-hidden=16-n_layer=1.paper.s0"


def experiment(tmp_path: Path) -> Path:
    """Two datasets not collected anywhere, a table on each, and a rig row."""
    path = tmp_path / "exp.toml"
    path.write_text(
        textwrap.dedent(
            f"""\
            [budgets.quick]
            epochs = 1
            steps_per_epoch = 20
            warmup_steps = 5
            eval_episodes = 2

            [datasets.tiny]
            id = "ctrlbox/stabilize/ux-tiny-v0"
            task = "stabilize"
            behavior = "lqr"
            episodes = 6

            [datasets.other]
            id = "ctrlbox/stabilize/ux-other-v0"
            task = "stabilize"
            behavior = "pd"

            [[grid]]
            table = "a"
            dataset = "tiny"
            models = ["bc", "dlstm"]
            {TINY}

            [[grid]]
            table = "b"
            dataset = "other"
            models = ["bc"]
            seeds = [0, 1]

            [[rig]]
            row = "BC row"
            cell = "{BC}"
            """
        )
    )
    return path


def folders(tmp_path: Path) -> list[str]:
    return ["--results", str(tmp_path / "res"), "--runs", str(tmp_path / "runs")]


def errors(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("error:")]


def test_only_repeated_selects_the_cells_of_any_pattern(tmp_path):
    exp = load_experiment(experiment(tmp_path))
    both = [c.id for c in exp.select(["b", "*.dlstm-*"])]
    # in the file's order, each once (a cell matching both patterns too)
    assert both == [
        "tiny.dlstm-K=4-hidden=16-n_layer=1.paper.s0",
        "other.bc.paper.s0",
        "other.bc.paper.s1",
    ]
    assert [c.id for c in exp.select(["s1", "other.bc.*"])] == [
        "other.bc.paper.s0",
        "other.bc.paper.s1",
    ]
    assert exp.select("b") == exp.select(["b"])
    assert len(exp.select(None)) == len(exp.select([])) == 4


def test_status_and_datasets_take_only_repeated(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    exp = experiment(tmp_path)
    out = ctrlbox("grid", "status", str(exp), "--budget", "quick", "--json",
                  "--only", "a", "--only", "other.bc.paper.s1", *folders(tmp_path))  # fmt: skip
    assert out.returncode == 0, out.stderr
    ids = [row["id"] for row in json.loads(out.stdout.splitlines()[-1])]
    assert ids == [BC, "tiny.dlstm-K=4-hidden=16-n_layer=1.paper.s0", "other.bc.paper.s1"]
    # the datasets of both patterns are collected, not only the last pattern's
    dry = ctrlbox("grid", "datasets", str(exp), "--dry-run", "--only", "a", "--only", "b")
    assert dry.returncode == 0, dry.stderr
    text = " ".join(dry.stderr.split())
    assert "--name ux-tiny" in text and "--name ux-other" in text
    one = ctrlbox("grid", "datasets", str(exp), "--dry-run", "--only", "b")
    assert "--name ux-other" in one.stderr and "ux-tiny" not in one.stderr


def test_run_with_only_repeated_waits_for_each_patterns_dataset_and_says_how_to_collect(
    tmp_path, monkeypatch
):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    exp = experiment(tmp_path)
    out = ctrlbox("grid", "run", str(exp), "--budget", "quick", "--only", "a", "--only",
                  "other.bc.*.s1", *folders(tmp_path))  # fmt: skip
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    # both patterns' cells wait: 2 on tiny, 1 on other (the last --only alone would be 1)
    assert "waiting: 2 cells need dataset ctrlbox/stabilize/ux-tiny-v0" in out.stderr
    assert "waiting: 1 cells need dataset ctrlbox/stabilize/ux-other-v0" in out.stderr
    (error,) = errors(out.stderr)
    assert "ctrlbox/stabilize/ux-tiny-v0, ctrlbox/stabilize/ux-other-v0" in error
    hint = f"ctrlbox grid datasets {exp} --only a --only 'other.bc.*.s1'"
    assert hint in error
    # the hint, run, collects exactly those two datasets
    dry = ctrlbox("grid", "datasets", str(exp), "--only", "a", "--only", "other.bc.*.s1",
                  "--dry-run")  # fmt: skip
    collected = [line.split(":")[0] for line in dry.stderr.splitlines()]
    assert collected == [
        "collect ctrlbox/stabilize/ux-tiny-v0",
        "collect ctrlbox/stabilize/ux-other-v0",
    ]


def test_an_only_that_matches_nothing_names_the_tables(tmp_path):
    exp = str(experiment(tmp_path))
    out = ctrlbox("grid", "status", exp, "--budget", "quick", "--only", "zzz", "--only", "yyy")
    assert out.returncode == 2
    (error,) = errors(out.stderr)
    assert "no cell matches --only 'zzz' or 'yyy'; tables: a, b" in error


def test_probe_with_nothing_to_probe_exits_1_naming_the_run_that_trains_it(tmp_path):
    exp = experiment(tmp_path)
    out = ctrlbox("grid", "probe", str(exp), "--budget", "quick", "--only", "b",
                  "--seed", "0", "--seed", "1", *folders(tmp_path))  # fmt: skip
    assert out.returncode == 1
    (error,) = errors(out.stderr)
    assert "nothing to probe: none of the 2 selected cells has a result and a checkpoint" in error
    # the whole selection is missing: the user's --only trains exactly it
    assert f"ctrlbox grid run {exp} --budget quick --only b --results" in error
    assert "probed 0 cells" not in out.stderr
    # with seed 0 alone, that seed's cells are named one by one (b's seed 1 is not needed)
    seed0 = ctrlbox("grid", "probe", str(exp), "--budget", "quick", "--only", "b",
                    *folders(tmp_path))  # fmt: skip
    assert seed0.returncode == 1
    (error,) = errors(seed0.stderr)
    assert "--only 'other.bc.paper.s0' --results" in error and "s1" not in error


def test_rig_with_no_checkpoint_exits_1_naming_the_run_that_trains_it(tmp_path):
    exp = experiment(tmp_path)
    out = ctrlbox("grid", "rig", str(exp), "--budget", "quick", *folders(tmp_path))
    assert out.returncode == 1
    (error,) = errors(out.stderr)
    assert "nothing to run on the rig: 1 cells of the selected rows have no checkpoint" in error
    assert f"ctrlbox grid run {exp} --budget quick --only '{BC}'" in error
    # a --only that holds no row lists the rows there are
    none = ctrlbox("grid", "rig", str(exp), "--budget", "quick", "--only", "x", "--only", "y")
    assert none.returncode == 2
    assert "holds 'x' or 'y'; rows: BC row" in none.stderr
