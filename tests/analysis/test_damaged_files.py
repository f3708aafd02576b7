"""Damaged files the analysis reads back: a result file that parses but lacks keys, is cut short,
is a list, holds NaN, is empty, binary, a folder, a pipe, /dev/zero, another cell's, of a newer
format; a damaged latency.json, dataset statistics, probe or rig file, paper_values.toml. Each is
named with what is wrong ("damaged") by `ctrlbox grid status` and `ctrlbox report` in one line,
never a traceback, and left out; everything committed under analysis/results still reads."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest
from clitools import ctrlbox

from ctrlbox.analysis.experiment import load_experiment
from ctrlbox.analysis.grid.cells import cell_state
from ctrlbox.analysis.records import RESULT_FORMAT
from ctrlbox.analysis.result_files import result_path

REPO = Path(__file__).resolve().parents[2]


def files():
    """ctrlbox.analysis.result_files, imported in the tests (what they test, not their set-up)."""
    from ctrlbox.analysis import result_files

    return result_files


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

[[grid]]
table = "expert"
dataset = "clean"
models = ["dt", "bc"]
seeds = [0, 1]
"""
CELL = "clean.dt.paper.s0"


def result_of(exp, cell_id: str, mean: float = 5.9) -> dict:
    """A result as analysis/grid/cells.py writes it (every key of its writer)."""
    cell = next(c for c in exp.cells if c.id == cell_id)
    row = {
        "epoch": 1,
        "step": 3000,
        "loss": 0.01,
        "return_mean": mean,
        "return_std": 0.01,
        "train_seconds": 600.0,
        "train_cpu_seconds": 590.0,
        "eval_seconds": 10.0,
        "steps_per_second": 5.0,
        "precision": "fp32",
        "loss_blocks": [0.02, 0.01],
    }
    return {
        "format": RESULT_FORMAT,
        "cell": cell.as_dict(),
        "budget": exp.budget("cpu").as_dict(),
        "dataset": {"id": exp.datasets[cell.dataset].id, "sha256": "0" * 64},
        "returns": [mean - 0.01, mean + 0.01],
        "mean": mean,
        "std": 0.01,
        "train_seconds": 1200.0,
        "train_cpu_seconds": 1180.0,
        "eval_seconds": 30.0,
        "steps_per_second": 5.0,
        "precision": "fp32",
        "device": "cpu",
        "learning_curve": [row, {**row, "epoch": 2, "step": 6000}],
        "code": {"git_commit": "abcdef1234567890", "torch": "2.13.0", "ctrlbox": "0.1.0"},
        "finished": "2026-01-01T00:00:00",
        "wall_seconds_this_run": 1250.0,
    }


@pytest.fixture
def grid(tmp_path):
    """An experiment of four cells, each with a good result file; returns (exp, results dir)."""
    exp_path = tmp_path / "exp.toml"
    exp_path.write_text(EXPERIMENT)
    exp = load_experiment(exp_path)
    results = tmp_path / "results"
    for cell in exp.cells:
        path = result_path(results, exp.budget("cpu"), cell)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result_of(exp, cell.id)))
    return exp, results


def damage(path: Path, how: str) -> None:
    data = json.loads(path.read_text())
    if how == "lacks std and code":
        del data["std"], data["code"]
    elif how == "truncated":
        path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
        return
    elif how == "a list":
        data = [1, 2, 3]
    elif how == "NaN mean":
        data["mean"] = math.nan
    elif how == "empty":
        path.write_text("")
        return
    elif how == "binary":
        path.write_bytes(bytes(range(256)) * 8)
        return
    elif how == "a folder":
        path.unlink()
        path.mkdir()
        return
    elif how == "a pipe":
        path.unlink()
        os.mkfifo(path)
        return
    elif how == "/dev/zero":
        path.unlink()
        path.symlink_to("/dev/zero")
        return
    elif how == "a symlink loop":
        path.unlink()
        path.symlink_to(path.name)
        return
    elif how == "another cell's":
        data["cell"]["id"] = "clean.bc.paper.s1"
    elif how == "negative std, a string return":
        data["std"] = -0.5
        data["returns"][1] = "5.9"
    elif how == "negative episode count":  # a learning curve with epoch 0 and a negative step
        data["learning_curve"][0]["step"] = -3000
    elif how == "a newer format version":
        data["format_version"] = 2
    elif how == "another format":
        data["format"] = "ctrlbox-probe"
    path.write_text(json.dumps(data))


# (how the file is damaged, what the message says is wrong)
CASES = [
    ("lacks std and code", "lacks `std`, `code`"),
    ("truncated", "is not valid JSON"),
    ("a list", "is [1, 2, 3] (a list), not an object"),
    ("NaN mean", "`mean` is nan, not a finite number"),
    ("empty", "is empty"),
    ("binary", "is not text"),
    ("a folder", "is a folder, not a file"),
    ("a pipe", "is a pipe, not a file"),
    ("/dev/zero", "is a device, not a file"),
    ("a symlink loop", "cannot be read: Too many levels of symbolic links"),
    ("another cell's", "holds the result of cell 'clean.bc.paper.s1', not of 'clean.dt.paper.s0'"),
    ("negative std, a string return", '`returns[1]` is "5.9" (a string), not a number'),
    ("negative episode count", "`learning_curve[0].step` is -3000, must be >= 0"),
    ("a newer format version", "has format version 2 (an integer); this ctrlbox reads version 1"),
    ("another format", "is not a ctrlbox grid result"),
]


@pytest.mark.parametrize(("how", "reason"), CASES, ids=[c[0] for c in CASES])
def test_a_damaged_result_file_is_named_with_what_is_wrong_and_left_out(
    grid, tmp_path, how, reason
):
    from ctrlbox.analysis.results_table import load_results

    exp, results = grid
    cell = next(c for c in exp.cells if c.id == CELL)
    path = result_path(results, exp.budget("cpu"), cell)
    damage(path, how)
    with pytest.raises(files().DamagedFileError) as err:
        files().load_result(path)
    assert reason in err.value.reason and err.value.path == path
    state = cell_state(results, tmp_path / "runs", exp.budget("cpu"), cell)
    assert state["state"] == "damaged"
    assert state["error"].startswith(f"{path}: ") and reason in state["error"]
    damaged: dict = {}
    loaded = load_results(exp, results, "cpu", "fp32", damaged)
    assert sorted(loaded) == sorted(c.id for c in exp.cells if c.id != CELL)  # the rest read
    assert list(damaged) == [path] and reason in damaged[path]


def test_the_negative_std_is_refused_on_its_own(grid):
    exp, results = grid
    path = result_path(results, exp.budget("cpu"), exp.cells[0])
    data = json.loads(path.read_text())
    data["std"] = -0.5
    path.write_text(json.dumps(data))
    with pytest.raises(files().DamagedFileError, match=r"`std` is -0\.5, must be >= 0"):
        files().load_result(path)


def test_a_good_result_file_reads_and_keys_a_newer_writer_adds_are_let_through(grid):
    exp, results = grid
    path = result_path(results, exp.budget("cpu"), exp.cells[0])
    data = json.loads(path.read_text())
    data["something_new"] = {"a": 1}
    data["format_version"] = 1
    path.write_text(json.dumps(data))
    assert files().load_result(path)["mean"] == 5.9
    assert files().load_result(path.with_name("nothing-here.json")) is None  # no file: not damaged


def test_every_file_committed_under_analysis_results_reads():
    """The validators are backward compatible with every committed file: none is damaged, and the
    report reads each result file the experiment names."""
    from ctrlbox.analysis.report.inputs import read_inputs

    root = REPO / "analysis" / "results"
    for path in root.glob("*/*.json"):
        if path.parent.name == "rig":
            assert files().load_rig(path) is not None
        elif path.parent.name == "datasets":
            assert files().load_dataset_stats(path) is not None
        else:
            assert files().load_result(path) is not None
    for path in root.glob("*/probes/*.json"):
        assert files().load_probe(path) is not None
    assert files().load_latency(root / "latency.json")["rows"]
    exp = load_experiment(REPO / "experiments" / "paper.toml")
    inputs = read_inputs(exp, root, "cpu")
    assert inputs.damaged == {}
    names = {p.stem for p in root.glob("cpu/*.json")} | {
        p.stem for p in root.glob("cpu-bf16/*.json")
    }
    ids = {c.id for c in exp.cells}
    assert set(inputs.results) == names & ids
    for folder, loaded in (("cpu", inputs.fp32), ("cpu-bf16", inputs.bf16)):
        assert set(loaded) == {p.stem for p in root.glob(f"{folder}/*.json")} & ids


def one_line(stderr: str, kind: str) -> list[str]:
    assert "Traceback" not in stderr, stderr
    return [line for line in stderr.splitlines() if line.startswith(f"{kind}:")]


def test_grid_status_shows_a_damaged_result_and_says_what_is_wrong(grid, tmp_path):
    exp, results = grid
    path = result_path(results, exp.budget("cpu"), next(c for c in exp.cells if c.id == CELL))
    damage(path, "lacks std and code")
    base = ["grid", "status", str(exp.path), "--budget", "cpu", "--results", str(results)]
    p = ctrlbox(*base, "--runs", str(tmp_path / "runs"), "--precision", "fp32")
    assert p.returncode == 0, p.stderr
    row = next(line for line in p.stdout.splitlines() if CELL in line)
    assert "damaged" in row
    assert "3 done, 0 running, 0 partial, 0 missing, 1 damaged of 4 cells" in p.stdout
    (warning,) = one_line(p.stderr, "warning")
    assert f"damaged result file {path}: lacks `std`, `code`" in warning
    assert f"--only '{CELL}'" in warning
    p = ctrlbox(*base, "--runs", str(tmp_path / "runs"), "--precision", "fp32", "--json")
    assert p.returncode == 0, p.stderr
    row = next(r for r in json.loads(p.stdout) if r["id"] == CELL)
    assert row["state"] == "damaged" and "lacks `std`" in row["damaged"][0]


def test_report_warns_about_a_damaged_file_lists_it_and_strict_refuses(grid, tmp_path):
    exp, results = grid
    path = result_path(results, exp.budget("cpu"), next(c for c in exp.cells if c.id == CELL))
    damage(path, "lacks std and code")
    (results / "latency.json").write_text('{"rows": [{"model": "bc", "runtime": "torch", "p5')
    base = ["report", "--experiment", str(exp.path), "--results", str(results), "--budget", "cpu"]
    p = ctrlbox(*base, "--out", str(tmp_path / "report"))
    assert p.returncode == 0, p.stderr
    warnings = one_line(p.stderr, "warning")
    assert len(warnings) == 2
    assert any(f"damaged {path}: lacks `std`, `code`" in w for w in warnings)
    assert any(f"damaged {results / 'latency.json'}: is not valid JSON" in w for w in warnings)
    assert "2 damaged files left out" in p.stderr
    text = (tmp_path / "report" / "REPORT.md").read_text()
    assert "## Damaged input files" in text
    assert f"- `{path}`: lacks `std`, `code`" in text
    assert "from 3 of 4 cells' result files" in text  # the damaged cell reads missing
    assert f"`{results / 'latency.json'}` is damaged (is not valid JSON" in text
    assert not (tmp_path / "report" / "figures" / "inference_time.png").exists()
    p = ctrlbox(*base, "--out", str(tmp_path / "strict"), "--strict")
    assert p.returncode == 1
    (error,) = one_line(p.stderr, "error")
    assert "2 damaged input files" in error and "nothing written" in error
    assert not (tmp_path / "strict").exists()


def test_a_report_without_damaged_files_has_no_damaged_section(grid, tmp_path):
    from ctrlbox.analysis.report.build import build_report, read_inputs

    exp, results = grid
    inputs = read_inputs(exp, results, "cpu", tmp_path / "no-paper.toml")
    assert inputs.damaged == {} and len(inputs.results) == 4
    assert "Damaged" not in build_report(inputs, tmp_path / "report").read_text()


def stats(**change) -> dict:
    good = {
        "format": "ctrlbox-dataset-stats",
        "episodes": 500,
        "return_mean": 5.98,
        "return_std": 0.005,
        "return_max": 5.99,
        "state_std": [0.05, 0.01, 0.27, 0.17],
        "occupied_cells": 402,
        "step_change_ratio": 0.02,
        "fraction_beyond_1V": 0.004,
        "phase": [{"alpha": [3.0, 3.1], "alpha_dot": [0.1, 0.0]}],
    }
    return {**good, **change}


@pytest.mark.parametrize(
    ("name", "content", "reason"),
    [
        ("datasets/clean.json", stats(episodes=-5), "`episodes` is -5, must be >= 1"),
        ("datasets/clean.json", stats(state_std="wide"), '`state_std` is "wide" (a string)'),
        ("datasets/clean.json", stats(fraction_beyond_1V=1.5), "must be <= 1"),
        (
            "datasets/clean.json",
            stats(phase=[{"alpha": [1.0, 2.0], "alpha_dot": [0.0]}]),
            "`phase[0].alpha` has 2 entries, `phase[0].alpha_dot` 1",
        ),
        ("datasets/clean.json", stats(format="something-else"), "`format` is"),
        ("cpu/probes/clean.dt.paper.s0.json", [], "is [] (a list), not an object"),
        ("cpu/probes/clean.dt.paper.s0.json", {"rtg": []}, "lacks `cell`"),
        (
            "rig/row.s0.json",
            {"format": "ctrlbox-rig-result", "row": "x", "mean": "high", "std": 0.1},
            '`mean` is "high" (a string), not a number',
        ),
        (
            "latency.json",
            {"rows": [{"model": "bc", "runtime": "torch", "p50_ms": "fast", "p99_ms": 1.0}]},
            "`rows[0].p50_ms`",
        ),
        (
            "latency.json",
            {"rows": [{"model": "bc", "runtime": "torch", "p50_ms": 0.0, "p99_ms": 1.0}]},
            "must be > 0",
        ),
    ],
)
def test_damaged_statistics_probe_rig_and_latency_files_are_named_and_left_out(
    grid, name, content, reason
):
    from ctrlbox.analysis.report.inputs import read_inputs

    exp, results = grid
    path = results / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(content))
    inputs = read_inputs(exp, results, "cpu", results / "no-paper.toml")
    assert list(inputs.damaged) == [path]
    assert reason in inputs.damaged[path]
    assert inputs.datasets == {} and inputs.probes == {} and inputs.rig == []
    assert inputs.latency == [] and len(inputs.results) == 4  # the good files still read


def test_a_good_statistics_file_and_a_damaged_paper_values_file(grid, tmp_path):
    from ctrlbox.analysis.report.inputs import read_inputs

    exp, results = grid
    (results / "datasets").mkdir()
    (results / "datasets" / "clean.json").write_text(json.dumps(stats()))
    paper = tmp_path / "paper.toml"
    paper.write_text('[[expert]]\nenv = "furuta-stabilize"\nmean = 0.4')  # cut short: no newline
    paper.write_text('[[expert]]\nenv = "furuta-stab')
    inputs = read_inputs(exp, results, "cpu", paper)
    assert inputs.datasets["clean"]["episodes"] == 500
    assert list(inputs.damaged) == [paper] and "is not valid TOML" in inputs.damaged[paper]
    assert inputs.paper == {}


def test_a_cell_saved_inside_an_epoch_is_partial_with_its_steps(grid, tmp_path):
    """A checkpoint saved inside an epoch (its meta's step) is a partial cell, before any epoch
    finished too; a damaged checkpoint config is a missing cell, not a traceback."""
    from ctrlbox.analysis.grid.cells import checkpoint_path

    exp, results = grid
    cell = next(c for c in exp.cells if c.id == CELL)
    result_path(results, exp.budget("cpu"), cell).unlink()
    ckpt = checkpoint_path(tmp_path / "runs", exp.budget("cpu"), cell)
    ckpt.mkdir(parents=True)
    config = ckpt / "config.json"
    base = ["grid", "status", str(exp.path), "--budget", "cpu", "--results", str(results)]
    base += ["--runs", str(tmp_path / "runs"), "--precision", "fp32"]
    for step, epochs, shown in ((1500, 0, "partial 0.5/2"), (4500, 1, "partial 1.5/2")):
        config.write_text(json.dumps({"meta": {"step": step}}))
        state = cell_state(results, tmp_path / "runs", exp.budget("cpu"), cell)
        assert (state["state"], state["steps"], state["epochs"]) == ("partial", step, epochs)
        p = ctrlbox(*base)
        assert p.returncode == 0, p.stderr
        assert shown in next(line for line in p.stdout.splitlines() if CELL in line)
        assert "3 done, 0 running, 1 partial, 0 missing of 4 cells" in p.stdout
    config.write_text('{"meta": {"step": "many"')
    assert cell_state(results, tmp_path / "runs", exp.budget("cpu"), cell)["state"] == "missing"
