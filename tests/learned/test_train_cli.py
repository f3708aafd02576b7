"""`ctrlbox train`, `eval --checkpoint` and `export` as a user runs them (a tiny BC)."""

from __future__ import annotations

import json

from clitools import ctrlbox

TINY_BC = ["--model-option", "hidden=16", "--model-option", "n_layer=1", "--model-option", "K=4"]


def test_train_then_eval_then_export_through_the_command_line(dataset, tmp_path):
    out = tmp_path / "bc"
    args = ["train", "--model", "bc", "--dataset", dataset, "--out", str(out)]
    budget = ["--epochs", "1", "--steps-per-epoch", "30", "--eval-episodes", "3", "--lr", "3e-3"]
    p = ctrlbox(*args, *budget, *TINY_BC)
    assert p.returncode == 0, p.stderr
    # The default warm-up (10000) is longer than 30 steps: the user is told what that means.
    assert "the learning rate peaks at 0% of --lr" in p.stderr.replace("\n", " ")
    last = json.loads(p.stdout.strip().splitlines()[-1])
    assert last["epoch"] == 1 and last["step"] == 30
    curve = json.loads((out / "learning_curve.json").read_text())
    assert curve[-1]["return_mean"] == last["return_mean"]

    # eval reports the same keys as run, for the checkpoint's policy on 3 batched episodes.
    p = ctrlbox(
        "eval", "--controller", "bc", "--checkpoint", str(out), "--task", "stabilize",
        "--episodes", "3", "--json",
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    assert summary["controller"] == "bc" and summary["episodes"] == 3
    assert summary["batch_size"] == 3 and len(summary["returns"]) == 3
    assert "a step of all 3" in p.stderr  # the table (stderr with --json): a batched step

    onnx = tmp_path / "bc.onnx"
    p = ctrlbox("export", "--checkpoint", str(out), "--onnx", str(onnx))
    assert p.returncode == 0, p.stderr
    assert onnx.stat().st_size > 0


def test_train_refuses_what_it_cannot_do_and_says_why(dataset, tmp_path):
    p = ctrlbox("train", "--model", "gpt", "--dataset", dataset, "--out", str(tmp_path / "x"))
    assert p.returncode == 2 and "valid models: dt, dlstm, bc" in p.stderr
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "notes.txt").write_text("mine")
    p = ctrlbox("train", "--model", "bc", "--dataset", dataset, "--out", str(taken))
    assert p.returncode == 2 and "use --resume" in p.stderr
    assert (taken / "notes.txt").read_text() == "mine"  # nothing of the user's lost
    p = ctrlbox("train", "--model", "bc", "--dataset", "ctrlbox/stabilize/nope-v0", "--out",
                str(tmp_path / "y"))  # fmt: skip
    assert p.returncode == 2 and "ctrlbox/stabilize/tiny-v0" in p.stderr  # lists what exists


def test_train_shows_progress_with_an_eta_in_a_log_before_its_first_epoch_ends(dataset, tmp_path):
    """Off a terminal (stderr a pipe) train prints plain progress lines inside the epoch: where
    in the epoch it is, the rate, and the time left of the epoch and of the run."""
    import os
    import subprocess
    import sys

    out = tmp_path / "bc"
    cmd = [sys.executable, "-m", "ctrlbox", "train", "--model", "bc", "--dataset", dataset,
           "--out", str(out), "--epochs", "2", "--steps-per-epoch", "400", "--eval-episodes", "2",
           "--warmup-steps", "10", *TINY_BC]  # fmt: skip
    env = {
        **os.environ,
        "COLUMNS": "200",
        "OMP_NUM_THREADS": "1",
        "CTRLBOX_PROGRESS_EVERY_S": "0.3",
    }
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert p.returncode == 0, p.stderr
    lines = p.stderr.splitlines()
    assert f"training bc on {dataset}: 2 epochs of 400 steps" in p.stderr
    first_epoch_end = next(i for i, line in enumerate(lines) if line.startswith("epoch 1:"))
    progress = [line for line in lines[:first_epoch_end] if line.startswith("training: ")]
    assert progress, p.stderr  # progress before the first epoch ended
    line = progress[0]
    assert "epoch 1/2 at " in line and "/400" in line and "steps/s" in line, line
    assert "epoch ~" in line and "run ~" in line and line.endswith(" left"), line
    # A line each 10 % and each CTRLBOX_PROGRESS_EVERY_S at most: not one a step.
    assert len([x for x in lines if x.startswith("training: ")]) < 80
    assert any(x.startswith("epoch 1: checkpoint written; evaluating 2 episodes") for x in lines)


def test_train_help_example_uses_a_dataset_readme_creates_and_agrees_on_the_warm_up():
    import re
    from pathlib import Path

    from ctrlbox.learned.train import TrainConfig

    readme = (Path(__file__).parents[2] / "README.md").read_text()
    commands = re.sub(r"\\\n\s*", " ", readme)  # join continued command lines
    made = {
        f"ctrlbox/{task}/{name}-v0"
        for task, name in re.findall(r"ctrlbox collect --task (\S+)[^\n]*?--name (\S+)", commands)
    }
    p = ctrlbox("train", "--help")
    assert p.returncode == 0, p.stderr
    help_text = " ".join(p.stdout.split())
    (example,) = re.findall(r"ctrlbox train --model \w+ --dataset (\S+)", help_text)
    assert example in made, (example, sorted(made))
    # The real default is stated, and the advice for a short budget is README's 1000.
    default = TrainConfig("bc", "d", "o").warmup_steps
    assert f"[default: {default}]" in help_text and "pass 1000" in help_text
    assert "--warmup-steps 1000" in readme and f"warm-up of {default} steps" in readme
