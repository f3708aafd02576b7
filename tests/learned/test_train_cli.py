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
