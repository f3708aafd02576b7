"""Provenance of grid results: ``grid run`` refuses code with uncommitted changes unless told,
and ``grid verify`` retrains a cell from what its result records and judges the returns by a
stated rule (analysis/grid/verify.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from clitools import ctrlbox, env_wide

from ctrlbox.analysis.grid import verify as pv
from ctrlbox.learned.train import DEFAULT_PRECISION, resolve_precision

_USED = resolve_precision(DEFAULT_PRECISION, "cpu")[0]
QUICK = "quick" if _USED == "fp32" else f"quick-{_USED}"
CELL = "tiny.bc-K=4-hidden=16-n_layer=1.paper.s0"


@pytest.fixture
def minari(dataset):
    """The session's tiny dataset (ctrlbox/stabilize/tiny-v0), for the subprocesses too."""
    return os.environ["MINARI_DATASETS_PATH"]


def experiment_file(tmp_path: Path) -> Path:
    path = tmp_path / "exp.toml"
    path.write_text(
        textwrap.dedent(
            """\
            [budgets.quick]
            epochs = 1
            steps_per_epoch = 20
            warmup_steps = 5
            eval_episodes = 2

            [datasets.tiny]
            id = "ctrlbox/stabilize/tiny-v0"
            task = "stabilize"
            behavior = "lqr"
            episodes = 6

            [[grid]]
            table = "t"
            dataset = "tiny"
            models = ["bc"]
            model_options = { hidden = 16, n_layer = 1, K = 4 }
            """
        )
    )
    return path


def folders(tmp_path: Path) -> list[str]:
    return ["--results", str(tmp_path / "results"), "--runs", str(tmp_path / "runs")]


def errors(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("error:")]


# ---------------------------------------------------------------------- the rule


def test_identical_returns_agree():
    v = pv.judge_returns([5.9, 5.8, 6.0], [5.9, 5.8, 6.0])
    assert v.agrees and v.identical and v.mean_difference == 0 and v.p_value == 1.0


def test_a_consistent_shift_beyond_the_tolerance_disagrees_even_on_two_episodes():
    v = pv.judge_returns([5.9, 5.8], [5.4, 5.3])
    assert not v.agrees and v.p_value < 0.01 and v.mean_difference == pytest.approx(-0.5)
    assert v.low_power


def test_a_consistent_shift_within_the_tolerance_agrees_however_significant():
    import numpy as np

    rec = np.random.default_rng(0).normal(5.9, 0.01, 30)
    v = pv.judge_returns(rec, rec + 0.001 + np.random.default_rng(1).normal(0, 1e-5, 30))
    assert v.p_value < 1e-10  # significant...
    assert v.agrees and not v.identical  # ...and too small to matter


def test_a_large_difference_agrees_only_where_the_spread_cannot_tell_it_from_noise():
    import numpy as np

    rng = np.random.default_rng(2)
    rec = rng.normal(3.0, 1.0, 30)
    noisy = rec + rng.normal(0.05, 1.0, 30)  # mean shift 0.05, spread 1: not significant
    v = pv.judge_returns(rec, noisy)
    assert abs(v.mean_difference) > pv.ATOL and v.p_value >= 0.01 and v.agrees
    shifted = rec - 0.5 + rng.normal(0, 0.05, 30)  # a shift of 0.5 with a spread of 0.05
    w = pv.judge_returns(rec, shifted)
    assert w.p_value < 0.01 and not w.agrees and not w.low_power


def test_returns_of_other_lengths_cannot_be_paired():
    with pytest.raises(ValueError, match="2 recorded, 3 retrained"):
        pv.judge_returns([1.0, 2.0], [1.0, 2.0, 3.0])


def test_first_difference_names_where_two_loss_traces_part():
    assert pv.first_difference([0.5, 0.25], [0.5, 0.25]) is None
    assert pv.first_difference([0.5, 0.25], [0.5, 0.2500001]).startswith("at value 2:")


# ---------------------------------------------------------------------- grid run and git


def _git(root: Path, *args: str) -> str:
    out = subprocess.run(["git", *args], cwd=root, check=True, capture_output=True, text=True)
    return out.stdout.strip()


def grid_in_repo(repo: Path, *args: str) -> subprocess.CompletedProcess:
    """``ctrlbox ARGS`` with ``repo`` as the checkout whose commit results record."""
    code = (
        "import sys; from pathlib import Path; import ctrlbox.analysis.records as g; "
        "g.SOURCE_ROOT = Path(sys.argv.pop(1)); sys.argv[0] = 'ctrlbox'; "
        "from ctrlbox.cli import main; main()"
    )
    return subprocess.run(
        [sys.executable, "-c", code, str(repo), *args],
        capture_output=True,
        text=True,
        timeout=600,
        env=env_wide(),
    )


def test_grid_run_refuses_uncommitted_code_unless_allowed_and_records_it(minari, tmp_path):
    repo = tmp_path / "repo"
    (repo / "analysis" / "results").mkdir(parents=True)
    (repo / "code.py").write_text("x = 1\n")
    (repo / "analysis" / "results" / "old.json").write_text("{}\n")
    _git(repo, "init", "-q")
    _git(repo, "add", ".")
    _git(repo, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "first")
    (repo / "code.py").write_text("x = 2\n")
    exp = experiment_file(tmp_path)
    run = ["grid", "run", str(exp), "--budget", "quick", *folders(tmp_path)]

    refused = grid_in_repo(repo, *run)
    assert refused.returncode == 2, refused.stderr
    (error,) = errors(refused.stderr)
    assert "uncommitted changes (code.py)" in error
    assert "--allow-dirty" in error and "git stash" in error and "nothing was trained" in error
    assert "Traceback" not in refused.stderr
    assert not list(tmp_path.glob("results/**/*.json"))

    allowed = grid_in_repo(repo, *run, "--allow-dirty")
    assert allowed.returncode == 0, allowed.stderr
    result = json.loads((tmp_path / "results" / QUICK / f"{CELL}.json").read_text())
    head = _git(repo, "rev-parse", "HEAD")
    assert result["allow_dirty"] is True
    assert result["code"]["git_commit"] == f"{head}+dirty"

    # committed, the code trains without the option, and the result is clean
    _git(repo, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qam", "second")
    (repo / "analysis" / "results" / "old.json").write_text('{"changed": 1}\n')  # results: data
    clean = grid_in_repo(repo, *run, "--force")
    assert clean.returncode == 0, clean.stderr
    result = json.loads((tmp_path / "results" / QUICK / f"{CELL}.json").read_text())
    assert "allow_dirty" not in result
    assert result["code"]["git_commit"] == _git(repo, "rev-parse", "HEAD")


# ---------------------------------------------------------------------- grid verify


def test_verify_reproduces_a_quick_cell_and_catches_altered_returns(minari, tmp_path):
    exp = experiment_file(tmp_path)
    trained = ctrlbox("grid", "run", str(exp), "--budget", "quick", "--allow-dirty",
                      *folders(tmp_path), timeout=600)  # fmt: skip
    assert trained.returncode == 0, trained.stderr
    path = tmp_path / "results" / QUICK / f"{CELL}.json"
    committed = {p: p.read_bytes() for p in tmp_path.glob("r*/**/*") if p.is_file()}

    def verify(*extra: str) -> subprocess.CompletedProcess:
        return ctrlbox("grid", "verify", str(exp), CELL, "--budget", "quick",
                       "--results", str(tmp_path / "results"), *extra, timeout=600)  # fmt: skip

    same = verify()
    assert same.returncode == 0, same.stdout + same.stderr
    out = same.stdout
    assert "dataset sha256: identical" in out
    assert "budget: identical" in out and "cell (model, options, seed): identical" in out
    assert "logged losses: identical" in out
    assert "paired t-test rejects a zero mean difference at alpha = 0.01" in out
    assert "mean paired difference" in out and "recorded" in out and "retrained" in out
    (verdict,) = [line for line in out.splitlines() if line.startswith("verdict:")]
    assert f"verdict: {CELL} agrees with its result" in verdict
    # the result and the checkpoint are as they were: the retraining went elsewhere
    assert committed == {p: p.read_bytes() for p in tmp_path.glob("r*/**/*") if p.is_file()}

    result = json.loads(path.read_text())
    result["returns"] = [r + 0.5 for r in result["returns"]]
    result["mean"] += 0.5
    path.write_text(json.dumps(result))
    altered = verify()
    assert altered.returncode == 1, altered.stdout + altered.stderr
    (verdict,) = [line for line in altered.stdout.splitlines() if line.startswith("verdict:")]
    assert f"verdict: {CELL} disagrees with its result" in verdict
    assert "> 0.01 and p = " in verdict


def test_verify_refuses_other_data_and_another_commit_before_training(minari, tmp_path):
    exp = experiment_file(tmp_path)
    trained = ctrlbox("grid", "run", str(exp), "--budget", "quick", "--allow-dirty",
                      *folders(tmp_path), timeout=600)  # fmt: skip
    assert trained.returncode == 0, trained.stderr
    path = tmp_path / "results" / QUICK / f"{CELL}.json"
    original = json.loads(path.read_text())

    def verify_with(change: dict, *extra: str) -> subprocess.CompletedProcess:
        result = json.loads(json.dumps(original))
        for key, value in change.items():
            result[key].update(value)
        path.write_text(json.dumps(result))
        return ctrlbox("grid", "verify", str(exp), CELL, "--budget", "quick",
                       "--results", str(tmp_path / "results"), *extra)  # fmt: skip

    other_data = verify_with({"dataset": {"sha256": "0" * 64}})
    assert other_data.returncode == 2
    (error,) = errors(other_data.stderr)
    assert "has SHA-256" in error and "the result records 000000000000" in error
    assert "retrained" not in other_data.stderr

    old = "1" * 40
    other_commit = verify_with({"code": {"git_commit": old}})
    assert other_commit.returncode == 2
    (error,) = errors(other_commit.stderr)
    assert f"the result records commit {old}, HEAD is " in error
    assert f"git checkout {old}" in error and "--allow-other-commit" in error
    assert "retrained" not in other_commit.stderr

    unknown = ctrlbox("grid", "verify", str(exp), "tiny.bc.paper.s0", "--budget", "quick")
    assert unknown.returncode == 2
    assert f"did you mean {CELL}?" in unknown.stderr


def test_returns_equal_but_for_rounding_are_no_difference():
    rec = [0.2, 0.3]
    back = [(r + 0.5) - 0.5 for r in rec]  # what a shift and its undoing leave
    v = pv.judge_returns(rec, back)
    assert v.agrees and v.p_value == 1.0
