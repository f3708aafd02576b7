"""Training, checkpoints in use, and the learned controllers in the loop (tiny models)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from ctrlbox import FurutaModel
from ctrlbox.controllers import ControlContext, ControllerError
from ctrlbox.registry import make_controller

TINY = {"hidden": 16, "n_layer": 1, "K": 4}


def config(dataset, out, model="dlstm", **kw):
    from ctrlbox.learned.train import TrainConfig

    base = dict(
        model=model,
        dataset=dataset,
        out=str(out),
        epochs=2,
        steps_per_epoch=40,
        batch_size=16,
        lr=3e-3,
        warmup_steps=10,
        eval_episodes=2,
        model_options=dict(TINY),
    )
    base.update(kw)
    return TrainConfig(**base)


@pytest.mark.parametrize("model", ["dt", "dlstm", "bc"])
def test_a_tiny_model_lowers_its_training_loss(dataset, tmp_path, model):
    from ctrlbox.learned.train import train

    curve = train(config(dataset, tmp_path / model, model=model, epochs=3))
    assert [row["epoch"] for row in curve] == [1, 2, 3]
    assert curve[-1]["loss"] < 0.5 * curve[0]["loss"]
    assert json.loads((tmp_path / model / "learning_curve.json").read_text()) == curve
    assert all(0 <= row["return_mean"] <= 6.0 for row in curve)


def test_training_is_deterministic_and_resumes_to_the_same_weights(dataset, tmp_path):
    import torch

    from ctrlbox.learned.checkpoint import load_checkpoint
    from ctrlbox.learned.train import train

    train(config(dataset, tmp_path / "a"))
    train(config(dataset, tmp_path / "b"))
    train(config(dataset, tmp_path / "c", epochs=1))
    train(config(dataset, tmp_path / "c"), resume=True)
    a, _, _ = load_checkpoint(tmp_path / "a")
    for other in ("b", "c"):
        m, _, _ = load_checkpoint(tmp_path / other)
        for (name, x), (_, y) in zip(a.state_dict().items(), m.state_dict().items(), strict=True):
            assert torch.equal(x, y), (other, name)


def test_a_run_killed_inside_an_epoch_resumes_from_the_step_it_saved(
    dataset, tmp_path, monkeypatch
):
    """Saves inside an epoch change nothing (dropout stays on after one: DT has dropout), and a run
    killed between two epochs' ends, even before the first, resumes to the uninterrupted weights,
    losses and learning curve."""
    import torch

    from ctrlbox.learned.checkpoint import load_checkpoint
    from ctrlbox.learned.train import train

    whole: list[float] = []
    curve = train(
        config(dataset, tmp_path / "a", model="dt"), on_step=lambda n, loss: whole.append(loss)
    )
    monkeypatch.setenv("CTRLBOX_CHECKPOINT_EVERY_S", "0")  # a save after every step

    def kill_at(step):
        def on_step(n, loss):
            if n == step:
                raise KeyboardInterrupt

        return on_step

    out = tmp_path / "b"
    for stop in (7, 53):  # inside the first epoch (none finished), then inside the second
        with pytest.raises(KeyboardInterrupt):
            train(config(dataset, out, model="dt"), resume=stop > 7, on_step=kill_at(stop))
        assert load_checkpoint(out)[2]["step"] == stop - 1  # the step before the kill's
    rest: list[float] = []
    resumed = train(
        config(dataset, out, model="dt"), resume=True, on_step=lambda n, loss: rest.append(loss)
    )
    assert rest == whole[52:]
    a, _, _ = load_checkpoint(tmp_path / "a")
    b, _, meta = load_checkpoint(out)
    assert meta["step"] == 80
    for (name, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(x, y), name
    for key in ("loss", "loss_blocks", "returns"):
        assert [row[key] for row in resumed] == [row[key] for row in curve], key
    assert resumed[1]["train_seconds"] > 0 and resumed[1]["train_cpu_seconds"] > 0


def test_a_damaged_epoch_progress_is_refused_on_resume(dataset, tmp_path, monkeypatch):
    from ctrlbox.learned.train import train

    monkeypatch.setenv("CTRLBOX_CHECKPOINT_EVERY_S", "0")
    out = tmp_path / "a"

    def kill(n, loss):
        if n == 8:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(config(dataset, out), on_step=kill)
    config_file = out / "config.json"
    saved = json.loads(config_file.read_text())
    assert len(json.loads(saved["training_state"]["epoch_progress"])["losses"]) == 7
    for progress, reason in (
        ("[1, 2]", "epoch_progress is damaged"),
        ('{"losses": [0.1]}', "7 steps into an epoch of 40, but not their losses"),
    ):
        saved["training_state"]["epoch_progress"] = progress
        config_file.write_text(json.dumps(saved))
        with pytest.raises(ValueError, match=reason):
            train(config(dataset, out), resume=True)


def test_a_bad_checkpoint_interval_is_refused_before_training(dataset, tmp_path, monkeypatch):
    from ctrlbox.learned.train import train

    monkeypatch.setenv("CTRLBOX_CHECKPOINT_EVERY_S", "-1")
    with pytest.raises(ValueError, match="CTRLBOX_CHECKPOINT_EVERY_S must be a number of seconds"):
        train(config(dataset, tmp_path / "a"))
    assert not (tmp_path / "a" / "config.json").exists()


def test_learned_controller_runs_in_the_loop_and_refuses_a_wrong_task(dataset, tmp_path):
    from ctrlbox.learned.train import evaluate_checkpoint, train

    out = tmp_path / "bc"
    train(config(dataset, out, model="bc", epochs=1))
    returns = evaluate_checkpoint(out, "stabilize", episodes=3)
    assert returns.shape == (3,) and np.all((returns >= 0) & (returns <= 6.0))
    model = FurutaModel()
    with pytest.raises(ControllerError, match="stabilize"):
        make_controller("bc", ControlContext(model, 0.004, task="swingup"), checkpoint=str(out))
    with pytest.raises(ControllerError, match="dlstm"):
        make_controller(
            "dlstm", ControlContext(model, 0.004, task="stabilize"), checkpoint=str(out)
        )
    # no checkpoint and none shipped for the task (stabilize has one: test_pretrained.py)
    with pytest.raises(ControllerError, match="needs a checkpoint"):
        make_controller("dt", ControlContext(None, 0.05, task="pendulum"))


def test_return_to_go_is_decremented_by_each_reward(dataset, tmp_path):
    from ctrlbox.learned.train import train

    out = tmp_path / "dt"
    train(config(dataset, out, model="dt", epochs=1))
    ctrl = make_controller(
        "dt",
        ControlContext(FurutaModel(), 0.004, task="stabilize"),
        checkpoint=str(out),
        target_return=5.0,
    )
    ctrl.reset(2)
    x = np.array([[0.0, np.pi, 0.0, 0.0], [0.1, np.pi - 0.1, 0.0, 0.0]])
    ctrl(x, None)
    ctrl(x, np.array([0.004, 0.002]))
    np.testing.assert_allclose(ctrl._rtg[:, -2:, 0], [[5.0, 4.996], [5.0, 4.998]], rtol=1e-6)
    assert list(ctrl._timesteps[0, -2:]) == [0, 1]


def test_zero_action_inputs_shows_the_model_zeros_for_its_past_actions(dataset, tmp_path):
    import torch

    from ctrlbox.learned.train import train

    out = tmp_path / "dlstm"
    train(config(dataset, out, model="dlstm", epochs=1))
    ctx = ControlContext(FurutaModel(), 0.004, task="stabilize")
    window = {"checkpoint": str(out), "streaming": False}  # the window this test reads
    normal = make_controller("dlstm", ctx, **window)
    zeroed = make_controller("dlstm", ctx, **window, zero_action_inputs=True)
    x = np.array([[0.3, np.pi - 0.2, 1.0, -2.0]])
    for ctrl in (normal, zeroed):
        ctrl.reset(1)
        for _ in range(6):
            u = ctrl(x, np.array([0.003]))
        ctrl.last = u

    def act(ctrl, actions):
        args = (ctrl._states, actions, ctrl._rtg, ctrl._timesteps, ctrl._mask)
        with torch.inference_mode():
            return ctrl.model.act(*(torch.from_numpy(a) for a in args)).numpy()[:, 0]

    seen = normal._actions.copy()
    seen[:, -1] = 0.0  # the newest action is not known when it is computed
    np.testing.assert_allclose(normal.last, act(normal, seen), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(zeroed.last, act(zeroed, np.zeros_like(seen)), rtol=1e-5, atol=1e-6)
    assert np.abs(zeroed._actions[:, :-1]).max() > 0  # its own past commands were not zero
    assert not np.allclose(normal.last, zeroed.last)  # and the model reads them


def test_onnx_runtime_acts_as_torch_and_refuses_an_export_gone_stale(dataset, tmp_path):
    from ctrlbox.learned.export import export_onnx
    from ctrlbox.learned.train import train

    out = tmp_path / "dt"
    train(config(dataset, out, model="dt", epochs=1))
    export_onnx(out, out / "policy.onnx")
    ctx = ControlContext(FurutaModel(), 0.004, task="stabilize")
    by_torch = make_controller("dt", ctx, checkpoint=str(out), target_return=5.0)
    by_onnx = make_controller("dt", ctx, checkpoint=str(out), target_return=5.0, runtime="onnx")
    rng = np.random.default_rng(3)
    for ctrl in (by_torch, by_onnx):
        ctrl.reset(1)
    for _ in range(8):  # more steps than K, so the window slides
        x = np.array([[0.0, np.pi, 0.0, 0.0]]) + rng.normal(0, 0.1, (1, 4))
        np.testing.assert_allclose(by_onnx(x, np.array([0.003])), by_torch(x, np.array([0.003])),
                                   rtol=0, atol=1e-5)  # fmt: skip
    train(config(dataset, out, model="dt", epochs=2), resume=True)  # new weights, same folder
    assert (out / "policy.onnx").exists()  # kept beside the checkpoint, but now stale
    with pytest.raises(ControllerError, match=r"other weights.*export it again"):
        make_controller("dt", ctx, checkpoint=str(out), runtime="onnx")


def test_a_learned_controller_runs_torch_on_one_thread_unless_told_otherwise(dataset, tmp_path):
    import torch

    from ctrlbox.learned.train import evaluate_checkpoint, train

    out = tmp_path / "bc"
    train(config(dataset, out, model="bc", epochs=1))
    ctx = ControlContext(FurutaModel(), 0.004, task="stabilize")
    torch.set_num_threads(2)
    make_controller("bc", ctx, checkpoint=str(out))
    assert torch.get_num_threads() == 1  # the steadiest per-step latency
    torch.set_num_threads(2)
    make_controller("bc", ctx, checkpoint=str(out), threads=0)
    assert torch.get_num_threads() == 2  # left alone
    evaluate_checkpoint(out, "stabilize", episodes=1)
    assert torch.get_num_threads() == 2  # a trainer's evaluation keeps the trainer's setting


def test_training_evaluates_on_the_plant_its_dataset_was_collected_on(tmp_path, monkeypatch):
    """A dataset collected on another rig (its parameters in its metadata): the evaluation after
    each epoch runs on that rig's plant, as `evaluate_checkpoint(params=...)` does, not on the
    paper's, where the same checkpoint returns something else."""
    from ctrlbox import FurutaParams
    from ctrlbox.learned.collect import collect_classical
    from ctrlbox.learned.datasets import dataset_info, write_dataset
    from ctrlbox.learned.train import evaluate_checkpoint, train

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    rig = FurutaParams(Mp=0.05, Lp=0.2, Cr=1e-3)
    episodes = collect_classical("stabilize", "lqr", 4, seed=0, show_progress=False, params=rig)
    extra = {"params_source": "heavy.toml", "params": dataclasses.asdict(rig)}
    write_dataset("ctrlbox/stabilize/heavy-v0", episodes, "stabilize", "lqr", "expert", extra)
    assert dataset_info("ctrlbox/stabilize/heavy-v0")["params"]["Mp"] == 0.05
    out = tmp_path / "bc"
    curve = train(config("ctrlbox/stabilize/heavy-v0", out, model="bc", epochs=1))
    kw = dict(episodes=2, seed=10_000, options={"streaming": False})
    on_rig = evaluate_checkpoint(out, "stabilize", params=rig, **kw)
    on_paper = evaluate_checkpoint(out, "stabilize", **kw)
    assert curve[0]["return_mean"] == pytest.approx(float(np.mean(on_rig)), abs=1e-12)
    assert abs(float(np.mean(on_rig)) - float(np.mean(on_paper))) > 1e-6
