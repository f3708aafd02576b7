"""Checkpoints (JSON + safetensors) and ONNX export: bit-exact round trips, refusals with reasons,
atomic replacement, ONNX Runtime against torch."""

import json
import os

import numpy as np
import pytest
import torch

import ctrlbox
from ctrlbox.learned import checkpoint as ckpt
from ctrlbox.learned.checkpoint import (
    CheckpointError,
    checkpoint_info,
    load_checkpoint,
    load_training_state,
    save_checkpoint,
)
from ctrlbox.learned.export import ExportError, OnnxPolicy, export_onnx, random_inputs
from ctrlbox.learned.models import make_model

TINY = {
    "dt": {"K": 5, "hidden": 16, "n_layer": 2, "n_head": 2, "max_ep_len": 64},
    "dlstm": {"K": 5, "hidden": 16, "n_layer": 2},
    "bc": {"K": 5, "hidden": 16, "n_layer": 2},
}
MEAN = np.array([0.1, -0.2, 0.3, 0.4, 1.5, -2.5], np.float32)
STD = np.array([0.7, 0.8, 0.9, 1.1, 3.3, 7.7], np.float32)


def tiny(kind, seed=0, **extra):
    torch.manual_seed(seed)
    return make_model(kind, **{**TINY[kind], **extra})


def meta(**extra):
    return {"task": "stabilize", "dataset_id": "lqr-100", "state_mean": MEAN, "state_std": STD,
            "step": 3000, **extra}  # fmt: skip


def outputs(model, config, seed=0):
    x = {k: torch.from_numpy(v) for k, v in random_inputs(config, seed=seed).items()}
    with torch.no_grad():
        return model.eval()(**x)


@pytest.mark.parametrize("kind", ["dt", "dlstm", "bc"])
def test_round_trip_is_bit_exact(tmp_path, kind):
    model, config = tiny(kind, timestep_init=0.02) if kind != "bc" else tiny(kind)
    save_checkpoint(tmp_path / "ck", model, config, meta())
    loaded, config2, meta2 = load_checkpoint(tmp_path / "ck", expect_kind=kind)
    assert config2 == config
    a, b = model.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) and a[k].dtype == b[k].dtype for k in a)
    assert torch.equal(outputs(model, config), outputs(loaded, config2))
    assert not loaded.training
    np.testing.assert_array_equal(np.float32(meta2["state_mean"]), MEAN)  # exact in JSON
    np.testing.assert_array_equal(np.float32(meta2["state_std"]), STD)
    assert meta2["kind"] == kind and meta2["task"] == "stabilize" and meta2["obs_dim"] == 6
    assert meta2["max_action"] == 5.0 and meta2["step"] == 3000
    assert meta2["dataset_id"] == "lqr-100" and meta2["code_version"] == ctrlbox.__version__
    assert not list((tmp_path / "ck").glob("*.pkl")) and not list(tmp_path.glob(".ck.*"))


def test_loading_does_not_move_the_global_rng(tmp_path):
    model, config = tiny("dt")
    save_checkpoint(tmp_path / "ck", model, config, meta())
    state = torch.get_rng_state()
    load_checkpoint(tmp_path / "ck")
    assert torch.equal(torch.get_rng_state(), state)


def adamw_steps(model, opt, n, seed):
    g = torch.Generator().manual_seed(seed)
    for _ in range(n):
        x = random_inputs(model.config, seed=int(torch.randint(0, 1000, (1,), generator=g)))
        loss = model.train()(**{k: torch.from_numpy(v) for k, v in x.items()}).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()


def test_optimizer_state_round_trip_resumes_identically(tmp_path):
    model, config = tiny("dlstm", dropout=0.0)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-4, weight_decay=1e-4)
    adamw_steps(model, opt, 3, seed=0)
    state = {"optimizer": opt.state_dict(), "rng": torch.get_rng_state(), "epoch": 2}
    save_checkpoint(tmp_path / "ck", model, config, meta(), training_state=state)

    resumed, _, _ = load_checkpoint(tmp_path / "ck")
    restored = load_training_state(tmp_path / "ck")
    opt2 = torch.optim.AdamW(resumed.parameters(), lr=1.0)
    opt2.load_state_dict(restored["optimizer"])
    assert restored["epoch"] == 2 and torch.equal(restored["rng"], state["rng"])
    assert opt2.state_dict()["param_groups"] == opt.state_dict()["param_groups"]
    for p, q in zip(
        opt.state_dict()["state"].values(), opt2.state_dict()["state"].values(), strict=True
    ):
        assert p.keys() == q.keys() and all(torch.equal(p[k], q[k]) for k in p)
    adamw_steps(model, opt, 2, seed=1)
    adamw_steps(resumed, opt2, 2, seed=1)
    for p, q in zip(model.parameters(), resumed.parameters(), strict=True):
        assert torch.equal(p, q)
    assert load_training_state(save_checkpoint(tmp_path / "nots", model, config, meta())) is None


@pytest.fixture
def saved(tmp_path):
    model, config = tiny("bc")
    return save_checkpoint(tmp_path / "ck", model, config, meta())


def test_truncated_weights_are_refused(saved):
    weights = saved / ckpt.WEIGHTS_FILE
    weights.write_bytes(weights.read_bytes()[:-100])
    with pytest.raises(
        CheckpointError, match=r"does not match the SHA-256 .*: the file is truncated"
    ):
        load_checkpoint(saved)


def test_corrupt_safetensors_with_a_matching_hash_is_refused_with_the_reason(saved):
    # Even where the recorded hash was updated (hand-edited checkpoint), safetensors' own
    # error comes out as a CheckpointError.
    import hashlib

    weights = saved / ckpt.WEIGHTS_FILE
    data = weights.read_bytes()[:20]
    weights.write_bytes(data)
    info = json.loads((saved / ckpt.CONFIG_FILE).read_text())
    info["weights_sha256"] = hashlib.sha256(data).hexdigest()
    (saved / ckpt.CONFIG_FILE).write_text(json.dumps(info))
    with pytest.raises(CheckpointError, match="not a readable safetensors file"):
        load_checkpoint(saved)


def test_missing_files_and_broken_json_are_refused(saved, tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nowhere")
    (saved / ckpt.CONFIG_FILE).write_text('{"format": "ctrlbox-checkpoint", "kind": ')
    with pytest.raises(CheckpointError, match="does not parse as JSON"):
        load_checkpoint(saved)
    (saved / ckpt.CONFIG_FILE).unlink()
    with pytest.raises(CheckpointError, match=r"has no config\.json"):
        load_checkpoint(saved)


def test_missing_weights_are_refused(saved):
    (saved / ckpt.WEIGHTS_FILE).unlink()
    with pytest.raises(CheckpointError, match=r"model\.safetensors is missing"):
        load_checkpoint(saved)


@pytest.mark.parametrize(
    ("expect", "wanted"),
    [
        ({"expect_kind": "dt"}, "model kind 'dt'"),
        ({"expect_task": "swingup"}, "task 'swingup'"),
        ({"expect_obs_dim": 4}, "observation size 4"),
    ],
)
def test_mismatched_kind_task_or_obs_size_is_refused_with_the_reason(saved, expect, wanted):
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(saved, **expect)
    message = str(err.value)
    assert "is a 'bc' model for task 'stabilize' with observation size 6" in message
    assert f"expected {wanted}" in message
    load_checkpoint(saved, expect_kind="bc", expect_task="stabilize", expect_obs_dim=6)


def test_weights_that_do_not_fit_the_config_are_refused(saved):
    info = json.loads((saved / ckpt.CONFIG_FILE).read_text())
    info["config"]["hidden"] = 24
    (saved / ckpt.CONFIG_FILE).write_text(json.dumps(info))
    with pytest.raises(CheckpointError, match=r"do not fit its config: mlp\.0\.weight: \(16, 30\)"):
        load_checkpoint(saved)
    info["config"]["hidden"], info["config"]["heads"] = 16, 2
    (saved / ckpt.CONFIG_FILE).write_text(json.dumps(info))
    with pytest.raises(CheckpointError, match=r"invalid bc config: .*no option.*heads"):
        load_checkpoint(saved)


def test_meta_that_contradicts_the_config_is_refused(tmp_path):
    model, config = tiny("dt")
    with pytest.raises(ValueError, match="obs_dim"):
        save_checkpoint(tmp_path / "a", model, config, meta(obs_dim=4))
    with pytest.raises(ValueError, match="state_mean"):
        save_checkpoint(tmp_path / "b", model, config, meta(state_mean=[0.0] * 4))
    with pytest.raises(ValueError, match="task"):
        save_checkpoint(tmp_path / "c", model, config, {"state_mean": MEAN, "state_std": STD})
    assert not list(tmp_path.iterdir())


def test_a_failed_write_leaves_the_old_checkpoint_intact(saved, tmp_path, monkeypatch):
    old_info = checkpoint_info(saved)
    old_model, _, _ = load_checkpoint(saved)
    new_model, new_config = tiny("bc", seed=1)
    real_write, written = ckpt.write_synced, []

    def write_then_fail(path, data):
        if written:  # the weights went out, the config does not
            real_write(path, data[: len(data) // 2])
            raise OSError("disk full")
        written.append(path)
        real_write(path, data)

    monkeypatch.setattr(ckpt, "write_synced", write_then_fail)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(saved, new_model, new_config, meta(step=4000))
    assert checkpoint_info(saved) == old_info
    kept, _, _ = load_checkpoint(saved)
    old_weights = old_model.state_dict()
    assert all(torch.equal(v, old_weights[k]) for k, v in kept.state_dict().items())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck"]  # no temporary folder left


def test_a_failed_rename_puts_the_old_checkpoint_back(saved, tmp_path, monkeypatch):
    old_info = checkpoint_info(saved)
    real_replace = os.replace

    def replace(src, dst):
        if ".tmp-" in str(src):
            raise OSError("rename refused")
        real_replace(src, dst)

    monkeypatch.setattr(ckpt.os, "replace", replace)
    with pytest.raises(OSError, match="rename refused"):
        save_checkpoint(saved, *tiny("bc", seed=1), meta(step=4000))
    assert checkpoint_info(saved) == old_info
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck"]


def test_replacing_a_checkpoint_replaces_it(saved, tmp_path):
    model, config = tiny("dlstm", seed=2)
    save_checkpoint(saved, model, config, meta(step=9000))
    loaded, _, meta2 = load_checkpoint(saved, expect_kind="dlstm")
    assert meta2["step"] == 9000
    assert torch.equal(outputs(loaded, config), outputs(model, config))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck"]


def test_replacing_a_checkpoint_keeps_the_files_beside_it(saved):
    # The learning curve and an exported policy.onnx live in the checkpoint folder: the next
    # epoch's save must not delete them (a stale training state is dropped, not carried).
    (saved / "learning_curve.json").write_text("[1]")
    (saved / "policy.onnx").write_bytes(b"onnx bytes")
    save_checkpoint(saved, *tiny("bc", seed=3), meta(step=5000))
    assert (saved / "learning_curve.json").read_text() == "[1]"
    assert (saved / "policy.onnx").read_bytes() == b"onnx bytes"
    assert load_checkpoint(saved, expect_kind="bc")[2]["step"] == 5000
    assert not (saved / ckpt.TRAINING_FILE).exists()


def test_a_folder_that_is_not_a_checkpoint_is_not_overwritten(tmp_path):
    run = tmp_path / "runs"
    run.mkdir()
    (run / "notes.txt").write_text("mine")
    with pytest.raises(CheckpointError, match="not a ctrlbox checkpoint; not overwriting"):
        save_checkpoint(run, *tiny("bc"), meta())
    assert (run / "notes.txt").read_text() == "mine"


def test_an_interrupted_replace_is_reported(saved, tmp_path):
    os.replace(saved, tmp_path / ".ck.old-123")  # as a crash between the two renames leaves it
    with pytest.raises(CheckpointError, match=r"interrupted save left \.ck\.old-123"):
        load_checkpoint(saved)


# --- ONNX ------------------------------------------------------------------------------------


@pytest.mark.parametrize(("kind", "compat"), [("dt", "paper"), ("dlstm", "paper"), ("bc", "paper"),
                                              ("dlstm", "release")])  # fmt: skip
def test_onnx_export_matches_torch(tmp_path, kind, compat):
    model, config = tiny(kind, compat=compat)
    save_checkpoint(tmp_path / "ck", model, config, meta())
    path = export_onnx(tmp_path / "ck", tmp_path / "policy.onnx")
    policy = OnnxPolicy(path)
    assert policy.kind == kind and policy.config["K"] == config.K
    assert policy.weights_sha256 == checkpoint_info(tmp_path / "ck")["weights_sha256"]
    np.testing.assert_array_equal(np.float32(policy.meta["state_mean"]), MEAN)
    model.eval()
    for seed in range(20):
        x = random_inputs(config, seed=100 + seed)
        with torch.no_grad():
            ref = model.act(**{k: torch.from_numpy(v) for k, v in x.items()}).numpy()
        got = policy.act(**x)
        assert got.shape == (1, config.act_dim) and got.dtype == np.float32
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-6)


def test_onnx_policy_refuses_a_window_of_the_wrong_size(tmp_path):
    model, config = tiny("dlstm")
    save_checkpoint(tmp_path / "ck", model, config, meta())
    policy = OnnxPolicy(export_onnx(tmp_path / "ck", tmp_path / "p.onnx"))
    x = random_inputs(config)
    x["states"] = x["states"][:, 1:]
    with pytest.raises(ValueError, match=r"states has shape \(1, 4, 6\).*\(1, 5, 6\)"):
        policy.act(**x)


def test_a_failed_onnx_check_writes_no_file(tmp_path):
    model, config = tiny("bc")
    save_checkpoint(tmp_path / "ck", model, config, meta())
    (tmp_path / "p.onnx").write_bytes(b"old")
    with pytest.raises(ExportError, match="differs from torch"):
        export_onnx(tmp_path / "ck", tmp_path / "p.onnx", atol=-1.0)
    assert (tmp_path / "p.onnx").read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck", "p.onnx"]
