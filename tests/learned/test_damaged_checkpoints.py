"""Damaged checkpoints, shipped policies and datasets: every file is checked before it is used.

A checkpoint whose weights are a folder, a symlink loop or /dev/zero, whose config.json is
missing, a folder, not an object, of wrong types or asks for a huge model is refused with the
reason (never read without bound, never a traceback); the shipped policies' files are checked
against the SHA-256 in their index on every ``pretrained:NAME`` load; ``ctrlbox export`` takes
``pretrained:NAME`` and writes where the user says, never into the installed package.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from clitools import ctrlbox, one_line_error

from ctrlbox.learned import pretrained
from ctrlbox.learned.checkpoint import (
    CheckpointError,
    checkpoint_info,
    load_checkpoint,
    load_training_state,
    save_checkpoint,
)
from ctrlbox.learned.models import make_model


@pytest.fixture
def ckpt(tmp_path) -> Path:
    """A tiny BC checkpoint of the stabilize task, with a training state."""
    torch.manual_seed(0)
    model, config = make_model("bc", hidden=8, n_layer=1, K=2)
    meta = {"task": "stabilize", "state_mean": [0.0] * 6, "state_std": [1.0] * 6}
    state = {"optimizer": {"step": torch.zeros(3)}, "note": "x"}
    return save_checkpoint(tmp_path / "bc", model, config, meta, training_state=state)


def edit_config(folder: Path, change) -> None:
    info = json.loads((folder / "config.json").read_text())
    change(info)
    (folder / "config.json").write_text(json.dumps(info))


def replace(path: Path, how: str) -> None:
    path.unlink()
    if how == "folder":
        path.mkdir()
    elif how == "loop":
        path.symlink_to(path.name)
    elif how == "/dev/zero":
        path.symlink_to("/dev/zero")
    elif how == "dangling":
        path.symlink_to("nothing-here")
    elif how == "pipe":
        os.mkfifo(path)


@pytest.mark.parametrize(
    ("file", "how", "reason"),
    [
        ("model.safetensors", "folder", "model.safetensors is a folder, not a file"),
        ("model.safetensors", "loop", "cannot be read: Too many levels of symbolic links"),
        ("model.safetensors", "/dev/zero", "model.safetensors is a device, not a file"),
        ("model.safetensors", "dangling", "is a symlink to nothing (nothing-here)"),
        ("model.safetensors", "pipe", "model.safetensors is a pipe, not a file"),
        ("config.json", "folder", "config.json is a folder, not a file"),
        ("config.json", "/dev/zero", "config.json is a device, not a file"),
        ("config.json", "loop", "config.json cannot be read: Too many levels"),
    ],
)
def test_a_checkpoint_file_that_is_not_a_regular_file_is_refused_unread(ckpt, file, how, reason):
    replace(ckpt / file, how)
    started = time.perf_counter()
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(ckpt)
    assert reason in str(err.value)
    assert time.perf_counter() - started < 10  # /dev/zero was not read until memory ran out


def test_a_weights_file_over_what_its_config_implies_is_refused(ckpt):
    from ctrlbox.learned.checkpoint import WEIGHTS_MARGIN

    weights = ckpt / "model.safetensors"
    size = weights.stat().st_size
    with weights.open("ab") as f:  # within the cap: read, and refused by its SHA-256
        f.truncate(size + 100)
    with pytest.raises(CheckpointError, match="does not match the SHA-256"):
        load_checkpoint(ckpt)
    with weights.open("ab") as f:
        f.truncate(size + 2 * WEIGHTS_MARGIN)  # beyond the cap: refused before it is read
    with pytest.raises(CheckpointError, match=r"MiB, more than the .* read at most"):
        load_checkpoint(ckpt)


def test_a_training_state_that_is_a_device_is_refused(ckpt):
    replace(ckpt / "training.safetensors", "/dev/zero")
    load_checkpoint(ckpt)  # the weights are fine
    with pytest.raises(CheckpointError, match=r"training\.safetensors is a device, not a file"):
        load_training_state(ckpt)


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        (lambda i: i.update(meta=[1, 2]), "`meta` is a list, not an object"),
        (lambda i: i.update(config="bc"), "`config` is a str, not an object"),
        (lambda i: i.update(kind=["bc"]), "`kind` is ['bc'], not a model name"),
        (lambda i: i["meta"].update(state_mean="abc"), "`meta.state_mean` must be a list of 6"),
        (lambda i: i["meta"].update(state_std=[1.0] * 5 + [0.0]), "positive finite numbers"),
        (lambda i: i["meta"].update(state_std=[1.0] * 5 + [float("nan")]), "`meta.state_std`"),
        (lambda i: i["meta"].update(task=7), "`meta.task` is 7, not a task name"),
        (lambda i: i["meta"].update(obs_dim="6"), "`meta.obs_dim` is '6'"),
        (lambda i: i["meta"].update(max_action=-1.0), "`meta.max_action` is -1.0"),
        (lambda i: i["meta"].update(target_return="high"), "`meta.target_return` is 'high'"),
        (lambda i: i.update(weights_sha256="abc"), "`weights_sha256` is 'abc', not a SHA-256"),
        (lambda i: i["config"].update(state_dim=4), "state_dim 4 is not meta.obs_dim 6"),
        (lambda i: i["config"].update(hidden=10**9), "hidden must be in [1, 65536], got 1e+09"),
        # Each size in its range, together too large to build:
        (lambda i: i["config"].update(hidden=65536, n_layer=256), "asks for a bc model of"),
        (lambda i: i["config"].update(hidden="wide"), "has an invalid bc config"),
        (lambda i: i.pop("weights_sha256"), "lacks weights_sha256"),
    ],
)
def test_a_config_json_of_wrong_types_or_sizes_is_refused_with_the_key(ckpt, change, reason):
    edit_config(ckpt, change)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(ckpt)
    assert reason in str(err.value)


def test_a_missing_config_json_and_one_that_is_not_json(ckpt):
    (ckpt / "config.json").write_bytes(b"\x00\xff" * 100)
    with pytest.raises(CheckpointError, match="does not parse as JSON"):
        load_checkpoint(ckpt)
    (ckpt / "config.json").unlink()
    with pytest.raises(CheckpointError, match=r"has no config\.json"):
        load_checkpoint(ckpt)


def test_eval_export_and_train_resume_end_in_one_line_on_a_damaged_checkpoint(
    ckpt, dataset, tmp_path
):
    edit_config(ckpt, lambda i: i["meta"].update(dataset_id=dataset))  # resumable on it
    replace(ckpt / "model.safetensors", "folder")
    wanted = f"checkpoint file {ckpt / 'model.safetensors'} is a folder, not a file"
    p = ctrlbox("eval", "-c", "bc", "--checkpoint", str(ckpt), "--task", "stabilize",
                "--episodes", "1")  # fmt: skip
    assert p.returncode == 2 and wanted in one_line_error(p.stderr)
    p = ctrlbox("export", "--checkpoint", str(ckpt), "--onnx", str(tmp_path / "x.onnx"))
    assert p.returncode == 2 and wanted in one_line_error(p.stderr)
    assert not (tmp_path / "x.onnx").exists()
    p = ctrlbox("train", "--model", "bc", "--dataset", dataset, "--out", str(ckpt), "--resume",
                "--epochs", "1", "--steps-per-epoch", "5", "--eval-episodes", "1",
                "--model-option", "hidden=8", "--model-option", "n_layer=1",
                "--model-option", "K=2")  # fmt: skip
    assert p.returncode == 2 and wanted in one_line_error(p.stderr)
    assert (ckpt / "model.safetensors").is_dir()  # nothing of the user's touched


GRID = """\
[budgets.quick]
epochs = 1
steps_per_epoch = 5
warmup_steps = 1
eval_episodes = 1

[datasets.tiny]
id = "{dataset}"
task = "stabilize"
behavior = "lqr"

[[grid]]
table = "pretrained"
dataset = "tiny"
models = ["bc"]
seeds = [0]
"""


def test_grid_probe_and_ship_end_in_one_line_on_a_damaged_checkpoint(ckpt, dataset, tmp_path):
    from ctrlbox.analysis.experiment import load_experiment
    from ctrlbox.analysis.records import RESULT_FORMAT

    exp_path = tmp_path / "exp.toml"
    exp_path.write_text(GRID.format(dataset=dataset))
    cell = load_experiment(exp_path).cells[0]
    runs, results = tmp_path / "runs", tmp_path / "results"
    (runs / "quick").mkdir(parents=True)
    shutil.copytree(ckpt, runs / "quick" / cell.id)
    row = {"epoch": 1, "step": 5, "loss": 0.1, "return_mean": 1.0, "return_std": 0.1}
    result = {
        "format": RESULT_FORMAT, "cell": cell.as_dict(), "budget": {},
        "dataset": {"id": dataset, "sha256": "0" * 64}, "returns": [1.0], "mean": 1.0,
        "std": 0.0, "train_seconds": 1.0, "train_cpu_seconds": 1.0, "learning_curve": [row],
        "code": {"git_commit": "x"},
    }  # fmt: skip
    (results / "quick").mkdir(parents=True)
    (results / "quick" / f"{cell.id}.json").write_text(json.dumps(result))
    weights = runs / "quick" / cell.id / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 1  # one bit: the recorded SHA-256 no longer fits
    weights.write_bytes(bytes(data))
    base = [str(exp_path), "--budget", "quick", "--results", str(results), "--runs", str(runs)]
    p = ctrlbox("grid", "probe", *base)
    assert p.returncode == 1
    error = one_line_error(p.stderr)
    assert f"{cell.id}: " in error and "does not match the SHA-256" in error
    assert not (results / "quick" / "probes").exists()
    p = ctrlbox("grid", "ship", *base, "--into", str(tmp_path / "shipped"))
    assert p.returncode == 1
    assert "does not match the SHA-256" in one_line_error(p.stderr)
    assert not (tmp_path / "shipped" / "index.json").exists()


# ---------------------------------------------------------------------- shipped policies


@pytest.fixture
def shipped(tmp_path, monkeypatch) -> Path:
    """A copy of the shipped set that ctrlbox reads instead of the installed one."""
    if not pretrained.index():
        pytest.skip("no shipped policies in this checkout: `make pretrained` builds them")
    folder = tmp_path / "pretrained"
    shutil.copytree(pretrained.PRETRAINED_DIR, folder)
    monkeypatch.setattr(pretrained, "PRETRAINED_DIR", folder)
    return folder


def make_bc(checkpoint: str):
    from ctrlbox.controllers.base import ControlContext
    from ctrlbox.model import FurutaModel
    from ctrlbox.registry import make_controller

    ctx = ControlContext(model=FurutaModel(backend="auto"), dt=0.004, task="stabilize")
    return make_controller("bc", ctx, checkpoint=checkpoint)


def test_shipped_weights_edited_together_with_their_recorded_hash_are_refused(shipped):
    from ctrlbox.controllers.base import ControllerError

    make_bc("pretrained:stabilize-bc")  # the copy as shipped loads
    entry = next(e for e in pretrained.index() if e["name"] == "stabilize-bc")
    weights = shipped / "stabilize-bc" / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 1
    weights.write_bytes(bytes(data))
    actual = hashlib.sha256(data).hexdigest()
    edit_config(shipped / "stabilize-bc", lambda i: i.update(weights_sha256=actual))
    load_checkpoint(shipped / "stabilize-bc")  # the checkpoint alone cannot tell
    with pytest.raises(ControllerError) as err:
        make_bc("pretrained:stabilize-bc")
    message = str(err.value)
    assert "\n" not in message
    assert "stabilize-bc: its weights are not the indexed ones" in message
    assert f"{weights} has SHA-256 {actual}, the index lists {entry['weights_sha256']}" in message
    assert "reinstall ctrlbox" in message and "make pretrained" in message


def test_a_shipped_config_json_edited_alone_is_refused(shipped):
    edit_config(shipped / "stabilize-bc", lambda i: i["meta"].update(target_return=1.0))
    with pytest.raises(
        pretrained.PretrainedError, match=r"its config\.json is not the indexed one"
    ):
        pretrained.resolve("pretrained:stabilize-bc")
    assert pretrained.resolve("pretrained:stabilize-dlstm") == shipped / "stabilize-dlstm"


def test_a_shipped_config_json_with_crlf_line_ends_still_matches(shipped):
    config = shipped / "stabilize-bc" / "config.json"
    config.write_bytes(config.read_bytes().replace(b"\n", b"\r\n"))  # a Windows checkout's
    assert pretrained.resolve("pretrained:stabilize-bc") == shipped / "stabilize-bc"


@pytest.mark.parametrize(
    ("damage", "reason"),
    [
        (lambda t: t[:300], "index.json is damaged: does not parse as JSON"),
        (lambda t: t.replace('"stabilize-bc"', '"../../bc"', 1), "'../../bc' is not a folder name"),
        (lambda t: t.replace('"weights_sha256": "55', '"weights_sha256": "zz', 1), "not a SHA-256"),
        (lambda t: '{"policies": {}}', "`policies` is not a list"),
    ],
)
def test_a_damaged_shipped_index_is_named_not_read_as_none_shipped(shipped, damage, reason):
    from ctrlbox.controllers.base import ControllerError

    index = shipped / "index.json"
    index.write_text(damage(index.read_text()))
    with pytest.raises(pretrained.PretrainedError, match="reinstall ctrlbox") as err:
        pretrained.index()
    assert reason in str(err.value)
    with pytest.raises(ControllerError, match="damaged"):
        make_bc("")  # the shipped default of the task
    with pytest.raises(ControllerError, match="damaged"):
        make_bc("pretrained:stabilize-bc")


def test_export_takes_a_shipped_policy_and_never_writes_into_the_package(tmp_path, monkeypatch):
    from ctrlbox.learned.export import OnnxPolicy

    entry = next((e for e in pretrained.index() if e["name"] == "stabilize-bc"), None)
    if entry is None:
        pytest.skip("no shipped stabilize-bc in this checkout")
    into_package = pretrained.PRETRAINED_DIR / "stabilize-bc" / "policy.onnx"
    try:
        p = ctrlbox(
            "export", "--checkpoint", "pretrained:stabilize-bc", "--onnx", str(into_package)
        )
        assert p.returncode == 2
        assert "inside the installed package's shipped policies" in one_line_error(p.stderr)
        assert not into_package.exists()
    finally:
        into_package.unlink(missing_ok=True)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    p = ctrlbox("eval", "-c", "bc", "--checkpoint", "pretrained:stabilize-bc", "--task",
                "stabilize", "--episodes", "2", "-o", "runtime=onnx", "--json")  # fmt: skip
    assert p.returncode == 2
    error = one_line_error(p.stderr)
    name = f"stabilize-bc-{entry['weights_sha256'][:12]}.onnx"
    cache = tmp_path / "cache" / "ctrlbox" / "onnx" / name
    assert f"`ctrlbox export --checkpoint pretrained:stabilize-bc --onnx {cache}`" in error
    assert str(pretrained.PRETRAINED_DIR) not in error
    p = ctrlbox("export", "--checkpoint", "pretrained:stabilize-bc", "--out", str(cache))
    assert p.returncode == 0, p.stderr
    assert OnnxPolicy(cache).weights_sha256 == entry["weights_sha256"]
    p = ctrlbox("eval", "-c", "bc", "--checkpoint", "pretrained:stabilize-bc", "--task",
                "stabilize", "--episodes", "2", "-o", "runtime=onnx", "--json")  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout.splitlines()[-1])["return_mean"] > 5.5  # the shipped policy


def test_an_onnx_path_that_is_a_device_is_refused(ckpt):
    from ctrlbox.learned.export import OnnxPolicy

    with pytest.raises(ValueError, match="/dev/zero is a device, not a file"):
        OnnxPolicy("/dev/zero")
    assert checkpoint_info(ckpt)["kind"] == "bc"


# ---------------------------------------------------------------------- datasets


def test_train_on_a_dataset_whose_metadata_is_a_device_or_of_wrong_types(
    dataset, tmp_path, monkeypatch
):
    from ctrlbox.learned.datasets import dataset_root

    root = tmp_path / "minari"
    shutil.copytree(dataset_root() / dataset, root / dataset)
    metadata = root / dataset / "data" / "metadata.json"
    good = json.loads(metadata.read_text())
    base = ["train", "--model", "bc", "--dataset", dataset, "--out", str(tmp_path / "out"),
            "--epochs", "1", "--steps-per-epoch", "5", "--eval-episodes", "1"]  # fmt: skip
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    metadata.unlink()
    metadata.symlink_to("/dev/zero")
    p = ctrlbox(*base)
    assert p.returncode == 2
    wanted = f"dataset {dataset}: {metadata} is a device, not a file"
    assert wanted in one_line_error(p.stderr)
    metadata.unlink()
    metadata.write_text(json.dumps({**good, "ctrlbox": {**good["ctrlbox"], "task": 7}}))
    p = ctrlbox(*base)
    assert p.returncode == 2
    assert "is damaged: its task is 7, not a task name" in one_line_error(p.stderr)
    assert not (tmp_path / "out").exists()
    assert np.isfinite(good["ctrlbox"]["return_mean"])
