"""The shipped policies: each loads, is the indexed weights, and still earns its listed return;
pretrained:NAME resolves, an unknown name lists the shipped ones, and no --checkpoint means the
shipped one of the task."""

from __future__ import annotations

import json

import numpy as np
import pytest
from clitools import ctrlbox

from ctrlbox.learned import pretrained

SHIPPED = pretrained.index()


def _params():
    for entry in SHIPPED:
        marks = [] if entry["task"] == "stabilize" else [pytest.mark.slow]
        yield pytest.param(entry, id=entry["name"], marks=marks)


@pytest.mark.parametrize("entry", list(_params()))
def test_a_shipped_policy_loads_matches_its_hash_and_earns_its_listed_return(entry):
    from ctrlbox.learned.train import evaluate_checkpoint

    pretrained.verify(entry["name"])
    returns = evaluate_checkpoint(pretrained.resolve(entry["name"]), entry["task"], 10, seed=3)
    assert len(returns) == 10
    assert abs(np.mean(returns) - entry["return_mean"]) <= 0.05, (np.mean(returns), entry)


def test_the_shipped_set_is_small_and_covers_both_tasks():
    if not SHIPPED:
        pytest.skip("no shipped policies in this checkout: `make pretrained` builds them")
    size = sum(p.stat().st_size for p in pretrained.PRETRAINED_DIR.rglob("*") if p.is_file())
    assert size <= 12 * 2**20
    assert {(e["task"], e["model"]) for e in SHIPPED} <= {
        (t, m) for t in ("stabilize", "swingup") for m in ("dt", "dlstm", "bc")
    }


def test_a_tampered_shipped_file_is_refused(dataset, tmp_path):
    from ctrlbox.learned.train import TrainConfig, train

    out = tmp_path / "run"
    train(
        TrainConfig(
            model="bc",
            dataset=dataset,
            out=str(out),
            epochs=1,
            steps_per_epoch=5,
            eval_episodes=1,
            model_options={"hidden": 8, "K": 2},
        )
    )
    folder = tmp_path / "shipped"
    summary = {"task": "stabilize", "model": "bc", "return_mean": 1.0, "return_std": 0.0}
    entry = pretrained.ship("stabilize-bc", out, summary, folder)
    assert pretrained.names(folder) == ["stabilize-bc"]
    assert pretrained.resolve("pretrained:stabilize-bc", folder) == folder / "stabilize-bc"
    assert pretrained.default_for("stabilize", "bc", folder) == "pretrained:stabilize-bc"
    assert pretrained.default_for("swingup", "bc", folder) is None
    assert not (folder / "stabilize-bc" / "training.safetensors").exists()  # weights only
    config = json.loads((folder / "stabilize-bc" / "config.json").read_text())
    assert "out" not in config["meta"]["train_config"]  # no folder of the training machine
    pretrained.verify("stabilize-bc", folder)
    index = json.loads((folder / "index.json").read_text())
    index["policies"][0]["weights_sha256"] = "0" * 64
    (folder / "index.json").write_text(json.dumps(index))
    with pytest.raises(pretrained.PretrainedError, match="not the indexed ones"):
        pretrained.verify("stabilize-bc", folder)
    with pytest.raises(pretrained.PretrainedError, match="shipped: stabilize-bc"):
        pretrained.resolve("pretrained:nosuch", folder)
    assert entry["weights_sha256"] != "0" * 64


def test_an_unknown_shipped_name_lists_the_shipped_ones():
    out = ctrlbox("run", "-c", "dlstm", "--checkpoint", "pretrained:nosuch", "--task", "stabilize")
    assert out.returncode == 2
    assert "no shipped policy 'nosuch'; shipped: " in out.stderr
    for name in pretrained.names():
        assert name in out.stderr
    assert "Traceback" not in out.stderr


def test_no_checkpoint_runs_the_shipped_policy_of_the_task_and_says_so():
    default = pretrained.default_for("stabilize", "bc")
    out = ctrlbox("run", "-c", "bc", "--task", "stabilize", "--episodes", "2", "--json")
    if default is None:
        assert out.returncode == 2
        assert "needs a checkpoint" in out.stderr and "ctrlbox pretrained" in out.stderr
        return
    assert out.returncode == 0, out.stderr
    assert f"running the shipped {default}" in out.stderr
    summary = json.loads(out.stdout.splitlines()[-1])
    assert summary["return_mean"] > 5.5


FAKE_SHA = "0" * 64


def _fake_index(folder, entries):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "index.json").write_text(json.dumps({"policies": entries}))


def test_the_listing_marks_a_policy_that_fails_its_task_and_never_cuts_the_dataset(
    tmp_path, monkeypatch
):
    import typer
    from typer.testing import CliRunner

    dataset = "ctrlbox/swingup/grid-energy-lqr-n05-v0"
    entries = [
        {"name": "swingup-dlstm", "task": "swingup", "model": "dlstm", "dataset": dataset,
         "steps": 6000, "return_mean": 5.161, "return_std": 0.009, "weights_sha256": FAKE_SHA},
        {"name": "swingup-dt", "task": "swingup", "model": "dt", "dataset": dataset,
         "steps": 6000, "return_mean": 0.242, "return_std": 0.035, "weights_sha256": FAKE_SHA},
    ]  # fmt: skip
    _fake_index(tmp_path / "shipped", entries)
    monkeypatch.setattr(pretrained, "PRETRAINED_DIR", tmp_path / "shipped")
    app = typer.Typer()
    app.command(name="pretrained")(pretrained.pretrained)
    app.command(name="x")(lambda: None)  # two commands: the name stays a subcommand
    runner = CliRunner()
    for columns in ("80", "200"):
        res = runner.invoke(app, ["pretrained"], env={"COLUMNS": columns})
        assert res.exit_code == 0, res.output
        assert res.output.count(dataset) == 2 and "…" not in res.output, res.output
        assert max(len(line) for line in res.output.splitlines()) <= int(columns)
        lines = res.output.splitlines()
        marked = [i for i, line in enumerate(lines) if "fails its task" in line]
        assert len(marked) == 2, res.output  # the failing row (or the line under it) and why
        assert "a return below 3.0" in lines[marked[-1]]
        failing_row = next(i for i, line in enumerate(lines) if "0.242" in line)
        assert marked[0] in (failing_row, failing_row + 1)
        assert not any("fails" in line for line in lines if "5.161" in line)
    res = runner.invoke(app, ["pretrained", "--json"])
    listed = {e["name"]: e["fails_task"] for e in json.loads(res.stdout)}
    assert listed == {"swingup-dlstm": False, "swingup-dt": True}


def test_onnx_runtime_on_a_shipped_policy_names_the_export_into_the_users_cache(
    tmp_path, monkeypatch
):
    entry = next((e for e in pretrained.index() if e["name"] == "stabilize-bc"), None)
    if entry is None:
        pytest.skip("no shipped stabilize-bc in this checkout")
    import os
    import subprocess
    import sys

    env = {**os.environ, "COLUMNS": "300", "XDG_CACHE_HOME": str(tmp_path / "cache")}
    cmd = [sys.executable, "-m", "ctrlbox", "run", "-c", "bc", "--task", "stabilize",
           "--episodes", "1", "-o", "runtime=onnx"]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=180, env=env)
    assert out.returncode == 2
    errors = [line for line in out.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in out.stderr, out.stderr
    cache = (
        tmp_path
        / "cache"
        / "ctrlbox"
        / "onnx"
        / f"stabilize-bc-{entry['weights_sha256'][:12]}.onnx"
    )
    assert f"`ctrlbox export --checkpoint pretrained:stabilize-bc --onnx {cache}`" in errors[0]
    assert "-o onnx_path=FILE" in errors[0]
    assert str(pretrained.PRETRAINED_DIR) not in errors[0]  # never into the installed package
    assert not list(pretrained.PRETRAINED_DIR.glob("**/*.onnx"))
