"""`train`, `export`, `collect` and `datasets`: mistakes and interruptions end in one clear line.

Each refusal is checked to come before any work: no checkpoint folder, ONNX file or dataset is
left behind, and nothing of the user's is touched.
"""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import time
from pathlib import Path

import pytest
from clitools import ctrlbox, ctrlbox_command, env_wide, one_line_error, read_until

TINY_BC = ["--model-option", "hidden=16", "--model-option", "n_layer=1", "--model-option", "K=4"]
QUICK = ["--epochs", "1", "--steps-per-epoch", "20", "--eval-episodes", "2"]


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory) -> Path:
    """A tiny BC checkpoint trained through the command line (umask 022)."""
    out = tmp_path_factory.mktemp("ck") / "bc"
    old = os.umask(0o022)
    try:
        p = ctrlbox("train", "--model", "bc", "--dataset", dataset, "--out", str(out), *QUICK,
                    *TINY_BC)  # fmt: skip
    finally:
        os.umask(old)
    assert p.returncode == 0, p.stderr
    return out


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--batch-size", "-5"], "--batch-size must be in [0, 1e+06], got -5"),
        (["--eval-episodes", "0"], "--eval-episodes must be in [1, 100000], got 0"),
        (["--lr", "nan"], "--lr must be a finite number, got nan"),
        (["--epochs", "0"], "--epochs must be in [1, 1e+06], got 0"),
        (["--device", "tpu"], "--device must be one of auto, cpu, cuda, got 'tpu'"),
        (["--model-option", "K=nan"], "--model-option K must be a finite int"),
        (["--model-option", "depth=3"], "'bc' models have no option(s) depth"),
    ],
)
def test_train_checks_its_options_before_the_first_step(dataset, tmp_path, args, message):
    out = tmp_path / "run"
    p = ctrlbox("train", "--model", "bc", "--dataset", dataset, "--out", str(out), *QUICK, *args)
    assert p.returncode == 2, p.stderr
    assert message in one_line_error(p.stderr)
    assert not out.exists()  # refused before anything was written


def test_train_refuses_an_out_it_cannot_write_or_would_spoil(dataset, tmp_path):
    base = ["train", "--model", "bc", "--dataset", dataset, *QUICK]
    a_file = tmp_path / "notes.txt"
    a_file.write_text("mine")
    p = ctrlbox(*base, "--out", str(a_file))
    assert p.returncode == 2
    assert "is a file, not a checkpoint folder" in one_line_error(p.stderr)
    assert a_file.read_text() == "mine"
    p = ctrlbox(*base, "--out", str(a_file / "run"))  # under a file: unwritable
    assert p.returncode == 2
    assert "cannot write the checkpoint folder" in one_line_error(p.stderr)
    p = ctrlbox(*base, "--out", "/proc/ctrlbox-test/run")  # even root cannot write there
    assert p.returncode == 2
    assert "cannot write the checkpoint folder" in one_line_error(p.stderr)


def test_resume_of_another_model_or_dataset_is_refused(trained, dataset, tmp_path):
    p = ctrlbox("train", "--model", "dlstm", "--dataset", dataset, "--out", str(trained),
                "--resume", *QUICK)  # fmt: skip
    assert p.returncode == 2
    assert "which was trained with --model bc" in one_line_error(p.stderr)
    other = tmp_path / "minari"
    env = {**env_wide(), "MINARI_DATASETS_PATH": str(other)}
    code = (
        "from ctrlbox.learned.collect import collect_classical as c;"
        "from ctrlbox.learned.datasets import write_dataset as w;"
        "w('ctrlbox/stabilize/other-v0', c('stabilize', 'pd', 2, seed=1, show_progress=False),"
        " 'stabilize', 'pd', 'expert')"
    )
    subprocess.run([ctrlbox_command()[0], "-c", code], env=env, check=True, timeout=120)
    p = subprocess.run(
        ctrlbox_command("train", "--model", "bc", "--dataset", "ctrlbox/stabilize/other-v0",
                        "--out", str(trained), "--resume", *QUICK),
        capture_output=True, text=True, env=env, timeout=180,
    )  # fmt: skip
    assert p.returncode == 2
    assert f"which was trained with --dataset {dataset}" in one_line_error(p.stderr)
    p = ctrlbox("train", "--model", "bc", "--dataset", dataset, "--out", str(tmp_path / "new"),
                "--resume", *QUICK)  # fmt: skip
    assert p.returncode == 2 and "does not exist" in one_line_error(p.stderr)


def _wait_for(proc: subprocess.Popen, text: str, timeout: float) -> str:
    import re

    found, seen = read_until(proc, re.escape(text), timeout)
    assert found, seen
    return seen


def test_ctrl_c_in_train_says_what_was_saved_and_how_to_resume(dataset, tmp_path):
    out = tmp_path / "bc"
    proc = subprocess.Popen(
        ctrlbox_command("train", "--model", "bc", "--dataset", dataset, "--out", str(out),
                        "--epochs", "1000", "--steps-per-epoch", "20", "--eval-episodes", "1",
                        *TINY_BC),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env_wide(),
    )  # fmt: skip
    try:
        _wait_for(proc, "epoch 1:", timeout=120)  # a log line per epoch: it is alive
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    line = one_line_error(err)
    assert f"the checkpoint in {out} holds step" in line
    assert line.endswith("--resume") and "ctrlbox train --model bc" in line
    assert (out / "config.json").is_file()


def test_ctrl_c_in_collect_exits_130_and_writes_nothing(dataset, tmp_path):
    env = {**env_wide(), "MINARI_DATASETS_PATH": str(tmp_path / "minari")}
    proc = subprocess.Popen(
        ctrlbox_command("collect", "--task", "stabilize", "--behavior", "lqr", "--episodes",
                        "10000", "--name", "big"),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    time.sleep(12)  # past the imports, well inside 10000 episodes
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted: nothing was written (ctrlbox/stabilize/big-v0 was not created)" in (
        one_line_error(err)
    )
    assert not (tmp_path / "minari" / "ctrlbox" / "stabilize" / "big-v0").exists()


def test_export_refuses_to_overwrite_and_to_write_onto_a_folder(trained, tmp_path):
    onnx = tmp_path / "policy.onnx"
    onnx.write_text("an older export")
    p = ctrlbox("export", "--checkpoint", str(trained), "--onnx", str(onnx))
    assert p.returncode == 2
    assert "pass --force to replace it" in one_line_error(p.stderr)
    assert onnx.read_text() == "an older export"
    started = time.monotonic()
    p = ctrlbox("export", "--checkpoint", str(trained), "--onnx", str(trained))
    assert p.returncode == 2
    assert "is a folder: name the file to write" in one_line_error(p.stderr)
    assert time.monotonic() - started < 30  # refused up front, not after the export
    p = ctrlbox("export", "--checkpoint", str(trained), "--onnx", str(tmp_path / "p.txt"))
    assert p.returncode == 2 and "needs a .onnx path" in one_line_error(p.stderr)


def test_export_reports_progress_and_follows_the_umask(trained, tmp_path):
    onnx = tmp_path / "policy.onnx"
    onnx.write_text("an older export")
    old = os.umask(0o022)
    try:
        p = ctrlbox("export", "--checkpoint", str(trained), "--onnx", str(onnx), "--force")
    finally:
        os.umask(old)
    assert p.returncode == 0, p.stderr
    assert "export: tracing the policy" in p.stderr and "export: checking ONNX Runtime" in p.stderr
    assert stat.S_IMODE(onnx.stat().st_mode) == 0o644


def test_checkpoints_and_learning_curves_follow_the_umask(trained):
    assert stat.S_IMODE(trained.stat().st_mode) == 0o755
    assert stat.S_IMODE((trained / "learning_curve.json").stat().st_mode) == 0o644
    assert stat.S_IMODE((trained / "config.json").stat().st_mode) == 0o644


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["-o", "threads=-3"], "option 'threads' of controller 'bc' must be in [0, 1024], got -3"),
        (["-o", "target_return=nan"], "option 'target_return' of controller 'bc' must be a finite"),
        (["--target-return", "inf"], "--target-return must be a finite number"),
    ],
)
def test_learned_controller_numbers_are_checked(trained, options, message):
    p = ctrlbox("run", "-c", "bc", "--checkpoint", str(trained), "--task", "stabilize", *options)
    assert p.returncode == 2, p.stderr
    assert message in one_line_error(p.stderr)


def test_a_non_onnx_file_as_onnx_path_is_one_line(trained, tmp_path):
    fake = tmp_path / "fake.onnx"
    fake.write_text("not a model")
    p = ctrlbox("run", "-c", "bc", "--checkpoint", str(trained), "--task", "stabilize",
                "-o", "runtime=onnx", "-o", f"onnx_path={fake}")  # fmt: skip
    assert p.returncode == 2, p.stderr
    assert f"{fake} is not an ONNX model" in one_line_error(p.stderr)


def test_a_checkpoint_task_mismatch_says_which_task_fits(trained):
    p = ctrlbox("run", "-c", "bc", "--checkpoint", str(trained), "--task", "swingup")
    assert p.returncode == 2
    assert "run it with --task stabilize" in one_line_error(p.stderr)
    p = ctrlbox("run", "-c", "dlstm", "--checkpoint", str(trained), "--task", "stabilize")
    assert p.returncode == 2
    assert "run it as --controller bc" in one_line_error(p.stderr)


def test_datasets_marks_a_truncated_or_incomplete_dataset_as_damaged(tmp_path):
    root = tmp_path / "minari"
    env = {**env_wide(), "MINARI_DATASETS_PATH": str(root)}
    code = (
        "from ctrlbox.learned.collect import collect_classical as c;"
        "from ctrlbox.learned.datasets import write_dataset as w;"
        "e = c('stabilize', 'lqr', 3, seed=0, show_progress=False);"
        "[w(f'ctrlbox/stabilize/{n}-v0', e, 'stabilize', 'lqr', 'expert') for n in "
        "('good', 'cut', 'short')]"
    )
    subprocess.run([ctrlbox_command()[0], "-c", code], env=env, check=True, timeout=120)
    data = root / "ctrlbox" / "stabilize"
    arrow = next((data / "cut-v0" / "data" / "1").glob("*.arrow"))
    with open(arrow, "r+b") as f:
        f.truncate(arrow.stat().st_size // 2)
    for path in sorted((data / "short-v0" / "data" / "2").iterdir()):
        path.unlink()
    p = subprocess.run(ctrlbox_command("datasets", "--json"), capture_output=True, text=True,
                       env=env, timeout=120)  # fmt: skip
    assert p.returncode == 0, p.stderr
    rows = {r["id"].split("/")[-1]: r for r in json.loads(p.stdout)}
    assert rows["good-v0"]["error"] is None
    assert rows["cut-v0"]["error"].startswith("damaged (episode 1:")
    assert rows["short-v0"]["error"].startswith("damaged (episode 2 has no data")
    p = subprocess.run(ctrlbox_command("datasets"), capture_output=True, text=True, env=env,
                       timeout=120)  # fmt: skip
    assert p.stdout.count("damaged") == 2


def test_progress_off_a_terminal_is_a_line_per_ten_percent(monkeypatch, capsys):
    from ctrlbox import console

    monkeypatch.setattr(console, "PROGRESS_QUIET_S", 0.0)
    update = console._progress_lines("training", 200, {"loss": ".3f"})
    for n in range(1, 201):
        update(n, loss=1.0 / n)
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("training")]
    assert [line.split()[1] for line in lines] == [f"{p}%" for p in range(10, 101, 10)]
    assert "(20/200), loss 0.050" in lines[0]


def test_collect_checks_its_numbers_before_collecting(tmp_path):
    env = {**env_wide(), "MINARI_DATASETS_PATH": str(tmp_path / "minari")}
    p = subprocess.run(
        ctrlbox_command("collect", "--task", "stabilize", "--behavior", "lqr",
                        "--action-noise", "inf", "--name", "x"),
        capture_output=True, text=True, env=env, timeout=120,
    )  # fmt: skip
    assert p.returncode == 2
    assert "--action-noise must be a finite number, got inf" in one_line_error(p.stderr)
    assert not (tmp_path / "minari").exists()


def test_ctrl_c_in_ppo_collect_stops_within_seconds_and_writes_nothing(tmp_path):
    """PPO's training prints its progress in a log, and a Ctrl-C during it ends the command at
    once (not after the seconds the interpreter's shutdown takes), with nothing written."""
    env = {
        **env_wide(),
        "MINARI_DATASETS_PATH": str(tmp_path / "minari"),
        "CTRLBOX_PROGRESS_EVERY_S": "0.5",
        "TMPDIR": str(tmp_path),
    }
    proc = subprocess.Popen(
        ctrlbox_command("collect", "--task", "pendulum", "--behavior", "ppo", "--quality",
                        "replay", "--ppo-timesteps", "1000000", "--name", "ppo"),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    try:
        seen = _wait_for(proc, "PPO timesteps: ", timeout=240)  # PPO trains: it says so
        assert "steps/s" in seen and " left" in seen, seen
        sent = time.monotonic()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
        took = time.monotonic() - sent
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert took < 3.0, f"Ctrl-C took {took:.1f} s"
    assert "interrupted: nothing was written (ctrlbox/pendulum/ppo-v0 was not created)" in (
        one_line_error(err)
    )
    assert not (tmp_path / "minari" / "ctrlbox" / "pendulum" / "ppo-v0").exists()
    assert not list(tmp_path.glob("ctrlbox-ppo-*"))  # the policy's temporary folder is gone
