"""Datasets, PPO, tiny trainings and the learned adapter on the gym tasks (pendulum,
inverted-pendulum)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from ctrlbox.controllers import ControlContext, ControllerError
from ctrlbox.learned.collect import collect_classical
from ctrlbox.learned.datasets import dataset_info, load_episodes, write_dataset
from ctrlbox.learned.episodes import episode_from_result
from ctrlbox.loop import simulate
from ctrlbox.registry import make_controller
from ctrlbox.tasks import get_task
from ctrlbox.tasks.task import episode_seed

GYM = ["pendulum", "inverted-pendulum"]
TINY = {"hidden": 16, "n_layer": 1, "K": 4}


@pytest.fixture(autouse=True)
def minari_root(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def collect(task, episodes=3, seed=1, noise=0.3):
    spec = get_task(task)
    data = collect_classical(task, spec.experts[0], episodes, seed, noise, show_progress=False)
    dataset_id = f"ctrlbox/{task}/tiny-v0"
    write_dataset(dataset_id, data, task, spec.experts[0], "expert")
    return dataset_id, data


@pytest.mark.parametrize("task", GYM)
def test_a_dataset_reads_back_exactly_and_replays_in_the_environment(task):
    import minari

    spec = get_task(task)
    dataset_id, data = collect(task)
    back = load_episodes(dataset_id)
    assert len(back) == 3
    for i, (result, stored) in enumerate(zip(data, back, strict=True)):
        written = episode_from_result(result, spec.horizon, spec)
        for key in ("observations", "actions", "rewards", "terminations", "truncations", "states"):
            assert stored[key].dtype == written[key].dtype, key
            assert np.array_equal(stored[key], written[key]), key
        assert stored["observations"].shape == (result.steps + 1, spec.obs_dim)
        assert stored["observations"].dtype == np.dtype(spec.obs_dtype)
        # Independently: the environment itself, reset with the episode's seed and given the
        # stored actions, reproduces the stored observations and rewards.
        env = gym.make(spec.env_id)
        obs, _ = env.reset(seed=episode_seed(1, i))
        observations, rewards = [obs], []
        for u in stored["actions"]:
            obs, r, *_ = env.step(u)
            observations.append(obs)
            rewards.append(r)
        assert np.array_equal(stored["observations"], np.array(observations))
        assert np.array_equal(stored["rewards"], np.array(rewards))
    dataset = minari.load_dataset(dataset_id)
    assert dataset.recover_environment().spec.id == spec.env_id
    assert dataset_info(dataset_id)["env_id"] == spec.env_id


def test_noisy_gym_data_keep_their_actions_in_the_action_space():
    _, data = collect("inverted-pendulum", noise=5.0)
    actions = np.concatenate([ep.actions for ep in data])
    assert np.abs(actions).max() == 3.0
    # Intended labels (the expert's command before the noise) on the very same run.
    applied = collect_classical("pendulum", "pendulum-energy", 2, 0, 1.0, show_progress=False)
    intended = collect_classical(
        "pendulum", "pendulum-energy", 2, 0, 1.0, show_progress=False, action_labels="intended"
    )
    for a, b in zip(applied, intended, strict=True):
        assert np.array_equal(a.states, b.states) and np.array_equal(a.rewards, b.rewards)
        assert not np.array_equal(a.actions, b.actions)
        assert np.abs(b.actions).max() <= 2.0


def test_ppo_on_pendulum_replays_every_training_episode_and_its_policy_reloads(tmp_path):
    from ctrlbox.learned.ppo import (
        collect_ppo_expert,
        load_ppo_policy,
        ppo_config_for,
        read_policy_info,
        train_ppo,
    )

    # The preset's rollouts are 1000 steps × n_envs; 2 envs and a 4000-step budget: 2 rollouts,
    # so every environment ran 2000 steps: 10 whole episodes each.
    cfg = ppo_config_for("pendulum", {"n_envs": 2, "n_epochs": 1})
    assert cfg.gamma == 0.9 and cfg.use_sde and cfg.n_steps == 1000
    policy, replay = train_ppo("pendulum", 4000, 0, tmp_path / "ppo", cfg, show_progress=False)
    assert len(replay) == 20
    assert all(len(ep["rewards"]) == 200 and ep["truncations"][-1] for ep in replay)
    assert not any(ep["terminations"].any() for ep in replay)
    write_dataset("ctrlbox/pendulum/replay-v0", replay, "pendulum", "ppo", "replay")
    back = load_episodes("ctrlbox/pendulum/replay-v0")
    assert np.array_equal(back[3]["observations"], replay[3]["observations"])
    assert np.array_equal(back[3]["actions"], replay[3]["actions"])
    assert read_policy_info(tmp_path / "ppo")["use_sde"] is True
    again = load_ppo_policy(tmp_path / "ppo")
    obs = np.random.default_rng(0).uniform(-1, 1, (5, 3)).astype(np.float32)
    assert np.array_equal(
        policy.predict(obs, deterministic=True)[0], again.predict(obs, deterministic=True)[0]
    )
    expert = collect_ppo_expert(again, "pendulum", 2, seed=0, show_progress=False)
    assert [ep.steps for ep in expert] == [200, 200]


@pytest.mark.parametrize(("task", "model"), [("pendulum", "dt"), ("inverted-pendulum", "dlstm")])
def test_a_tiny_training_evaluates_on_the_task(task, model, tmp_path):
    from ctrlbox.learned.checkpoint import checkpoint_info
    from ctrlbox.learned.train import TrainConfig, evaluate_checkpoint, train

    spec = get_task(task)
    dataset_id, _ = collect(task)
    cfg = TrainConfig(
        model=model,
        dataset=dataset_id,
        out=str(tmp_path / "run"),
        epochs=1,
        steps_per_epoch=3,
        batch_size=8,
        warmup_steps=1,
        eval_episodes=2,
        return_scale=spec.return_scale,
        model_options=TINY,  # max action and timestep-embedding size: train takes the task's
    )
    curve = train(cfg)
    assert len(curve) == 1
    info = checkpoint_info(tmp_path / "run")
    assert info["meta"]["task"] == task
    assert info["config"]["max_action"] == spec.max_action
    assert info["config"]["max_ep_len"] == spec.horizon
    returns = evaluate_checkpoint(tmp_path / "run", task, episodes=3, seed=0)
    assert returns.shape == (3,)
    # The same policy through the vector run: episodes as long as the task allows.
    ctx = ControlContext(None, spec.dt, task)
    policy = make_controller(model, ctx, checkpoint=str(tmp_path / "run"))
    result = simulate(policy, spec, 3, seed=0)
    np.testing.assert_allclose(result.returns, returns)
    for ep in result.episodes:
        assert ep.steps == spec.horizon or (ep.terminated and ep.steps < spec.horizon)
        assert np.abs(ep.actions).max() <= spec.max_action
    if task == "pendulum":
        assert [ep.steps for ep in result.episodes] == [200, 200, 200]
    else:
        # InvertedPendulum-v5 pays 1 a step, but not for the step that ends it.
        lengths = [ep.steps - ep.terminated for ep in result.episodes]
        assert returns.tolist() == lengths


def test_models_take_their_sizes_from_the_task():
    from ctrlbox.learned.models import make_model, task_defaults

    _, dt = make_model("dt", task="pendulum")
    assert (dt.state_dim, dt.act_dim, dt.max_action, dt.max_ep_len) == (3, 1, 2.0, 200)
    _, bc = make_model("bc", task="inverted-pendulum", K=5)
    assert (bc.state_dim, bc.max_action, bc.K) == (4, 3.0, 5)
    _, furuta = make_model("dlstm", task="swingup")
    assert (furuta.state_dim, furuta.max_action, furuta.max_ep_len) == (6, 5.0, 1500)
    assert task_defaults("bc", "pendulum") == {"max_action": 2.0}  # BC has no timestep embedding


def test_a_checkpoint_of_one_task_is_refused_on_another(tmp_path):
    from ctrlbox.learned.train import TrainConfig, train

    dataset_id, _ = collect("pendulum")
    out = tmp_path / "bc"
    train(
        TrainConfig(
            model="bc",
            dataset=dataset_id,
            out=str(out),
            epochs=1,
            steps_per_epoch=2,
            eval_episodes=1,
            model_options=TINY,
        )
    )
    spec = get_task("inverted-pendulum")
    with pytest.raises(ControllerError, match="task 'pendulum'"):
        make_controller("bc", ControlContext(None, spec.dt, spec.name), checkpoint=str(out))
    pendulum = get_task("pendulum")
    policy = make_controller("bc", ControlContext(None, pendulum.dt, None), checkpoint=str(out))
    assert policy.task.name == "pendulum"  # no task in the context: the checkpoint's
    with pytest.raises(ControllerError, match=r"\(B, 3\)"):
        policy(np.zeros((1, 4)))
