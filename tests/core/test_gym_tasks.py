"""The gym tasks (pendulum, inverted-pendulum): their records, the vector runs, the experts and
their LQR designs, against gymnasium and scipy."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import scipy.linalg
from clitools import ctrlbox
from gymnasium.utils.env_checker import check_env

from ctrlbox.controllers import ControlContext, ControllerError
from ctrlbox.loop import simulate
from ctrlbox.registry import make_controller
from ctrlbox.tasks import TASKS, get_task
from ctrlbox.tasks.task import episode_seed

GYM = ["pendulum", "inverted-pendulum"]


def expert(task: str, **options):
    spec = get_task(task)
    return make_controller(spec.experts[0], ControlContext(None, spec.dt, task), **options)


@pytest.mark.parametrize("task", GYM)
def test_a_task_record_says_what_its_environment_is(task):
    spec = get_task(task)
    env = gym.make(spec.env_id)
    check_env(env.unwrapped, skip_render_check=True)
    assert spec.kind == "gym" and spec.is_gym
    assert spec.horizon == env.spec.max_episode_steps
    assert spec.dt == pytest.approx(env.unwrapped.dt)
    assert (spec.obs_dim,) == env.observation_space.shape == (spec.state_dim,)
    assert np.dtype(spec.obs_dtype) == env.observation_space.dtype
    assert (spec.act_dim,) == env.action_space.shape
    assert spec.max_action == env.action_space.high[0] == -env.action_space.low[0]
    assert spec.max_action == {"pendulum": 2.0, "inverted-pendulum": 3.0}[task]
    env.close()


def test_every_task_has_its_numbers():
    assert [(t.name, t.horizon, t.max_action, t.obs_dim) for t in TASKS.values()] == [
        ("swingup", 1500, 5.0, 6),
        ("stabilize", 1500, 5.0, 6),
        ("pendulum", 200, 2.0, 3),
        ("inverted-pendulum", 1000, 3.0, 4),
    ]
    assert get_task("inverted-pendulum").max_return == 1000.0
    assert get_task("swingup").max_return == pytest.approx(6.0)


def test_an_unknown_task_lists_the_valid_ones():
    with pytest.raises(ValueError, match="valid tasks: swingup, stabilize, pendulum, inverted"):
        get_task("cartpole")


@pytest.mark.parametrize("task", GYM)
def test_a_vector_run_is_the_environment_stepped_one_by_one(task):
    # A plain gym.make environment, no vector API, reset with the episode's seed and given the
    # episode's actions, goes through the same observations and rewards, and ends where it did.
    spec = get_task(task)
    result = simulate(expert(task), spec, episodes=3, seed=7, batch_size=2)
    env = gym.make(spec.env_id)
    for i, episode in enumerate(result.episodes):
        obs, _ = env.reset(seed=episode_seed(7, i))
        rewards, observations, done = [], [obs], False
        # What the environment got: the controller's action clipped to the action space.
        assert np.array_equal(
            episode.applied, np.clip(episode.actions, -spec.max_action, spec.max_action)
        )
        for u in episode.applied:
            assert not done
            assert abs(u) <= spec.max_action
            obs, r, terminated, truncated, _ = env.step(np.array([u], dtype=np.float32))
            rewards.append(r)
            observations.append(obs)
            done = terminated or truncated
        assert done and episode.terminated == terminated
        assert np.array_equal(episode.states, np.array(observations, dtype=float))
        assert np.array_equal(episode.rewards, np.array(rewards))
    env.close()


def test_episodes_do_not_depend_on_the_batch_size():
    spec = get_task("pendulum")
    one = simulate(expert("pendulum"), spec, episodes=4, seed=3, batch_size=1)
    four = simulate(expert("pendulum"), spec, episodes=4, seed=3, batch_size=4)
    assert np.array_equal(one.returns, four.returns)
    assert len(set(one.returns.round(6))) == 4  # four different starts


def test_a_terminated_episode_stops_there():
    # A pole pushed one way falls: the episode ends at the step that leaves |φ| ≤ 0.2 rad, and
    # InvertedPendulum-v5 pays 1 for every step but that one.
    class Push:
        name = "push"

        def reset(self, batch_size=1):
            pass

        def __call__(self, x, reward=None):
            return np.full(len(x), 3.0)

    result = simulate(Push(), get_task("inverted-pendulum"), episodes=3, seed=0)
    for episode in result.episodes:
        assert episode.terminated and 1 < episode.steps < 100
        assert episode.episode_return == episode.steps - 1
        assert abs(episode.states[-1, 1]) > 0.2 >= abs(episode.states[-2, 1])


def test_pendulum_expert_reaches_minus_200_over_30_episodes():
    returns = simulate(expert("pendulum"), get_task("pendulum"), episodes=30, seed=0).returns
    assert returns.mean() >= -200.0, returns
    assert returns.mean() == pytest.approx(-152.31, abs=0.01)  # the README's number


def test_inverted_pendulum_expert_holds_every_episode_1000_steps():
    spec = get_task("inverted-pendulum")
    returns = simulate(expert("inverted-pendulum"), spec, episodes=30, seed=0).returns
    assert np.all(returns == 1000.0), returns


def test_pendulum_lqr_is_the_riccati_solution_and_the_linearization_the_environment():
    c = expert("pendulum")
    Q, R = np.diag(c.options.Q), np.array([[c.options.R]])
    P = scipy.linalg.solve_continuous_are(c.A, c.B, Q, R)
    np.testing.assert_allclose(c.K, (np.linalg.solve(R, c.B.T @ P)).ravel(), rtol=1e-8)
    assert np.all(np.linalg.eigvals(c.A - c.B @ c.K[None]).real < 0)
    # Pendulum-v1's rate update is θ̇' = θ̇ + dt (3g/(2l) sin θ + 3u/(m l²)): its derivative in
    # (θ, u) at upright, over dt, is the second row of (A, B).
    env = gym.make("Pendulum-v1").unwrapped
    env.reset(seed=0)

    def rate_after(theta, u):
        env.state = np.array([theta, 0.0])
        env.step(np.array([u], dtype=np.float32))
        return env.state[1]

    h = 1e-3
    d_theta = (rate_after(h, 0.0) - rate_after(-h, 0.0)) / (2 * h) / env.dt
    d_u = (rate_after(0.0, 0.5) - rate_after(0.0, -0.5)) / 1.0 / env.dt
    assert d_theta == pytest.approx(c.A[1, 0], rel=1e-5)
    assert d_u == pytest.approx(c.B[1, 0], rel=1e-5)


def test_inverted_pendulum_lqr_is_the_riccati_solution_of_the_environments_step():
    c = expert("inverted-pendulum")
    Q, R = np.diag(c.options.Q), np.array([[c.options.R]])
    P = scipy.linalg.solve_discrete_are(c.Ad, c.Bd, Q, R)
    K = np.linalg.solve(R + c.Bd.T @ P @ c.Bd, c.Bd.T @ P @ c.Ad).ravel()
    np.testing.assert_allclose(c.K, K, rtol=1e-6)
    assert np.all(np.abs(np.linalg.eigvals(c.Ad - c.Bd @ c.K[None])) < 1)
    # The model against the environment's own step (RK4, 2 frames), by centred differences.
    env = gym.make("InvertedPendulum-v5").unwrapped
    env.reset(seed=0)

    def step(x, u):
        env.set_state(x[:2].copy(), x[2:].copy())
        env.do_simulation(np.array([u]), env.frame_skip)
        return np.concatenate([env.data.qpos, env.data.qvel])

    eps = 1e-6
    A = np.stack(
        [(step(eps * e, 0.0) - step(-eps * e, 0.0)) / (2 * eps) for e in np.eye(4)], axis=1
    )
    B = (step(np.zeros(4), eps) - step(np.zeros(4), -eps)) / (2 * eps)
    np.testing.assert_allclose(c.Ad, A, atol=5e-5)
    np.testing.assert_allclose(c.Bd[:, 0], B, atol=5e-5)


def test_an_expert_refuses_an_input_of_another_task():
    with pytest.raises(ControllerError, match=r"shape \(3,\) or \(B, 3\)"):
        expert("pendulum")(np.zeros((2, 4)))
    with pytest.raises(ControllerError, match=r"unknown option 'q'.*valid options: Q, R"):
        expert("inverted-pendulum", q=1)


def test_eval_runs_a_gym_task_and_refuses_furuta_options():
    done = ctrlbox(
        "eval", "-c", "invpend-lqr", "--task", "inverted-pendulum", "--episodes", "2", "--json"
    )
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["returns"] == [1000.0, 1000.0] and summary["target"] == "gymnasium"
    refused = ctrlbox("run", "-c", "pendulum-energy", "--task", "pendulum", "--sensor-model")
    assert refused.returncode == 2
    assert "--sensor-model: Furuta-task options" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1
    unknown = ctrlbox("run", "-c", "lqr", "--task", "cartpole")
    assert unknown.returncode == 2 and "inverted-pendulum" in unknown.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["-c", "lqr", "--task", "pendulum"], "'lqr' runs on swingup, stabilize, not on"),
        (["-c", "energy+lqr", "--task", "pendulum"], "a handover pair (energy+lqr) runs on"),
        (["-c", "pendulum-energy", "--task", "swingup"], "runs on pendulum, not on 'swingup'"),
        (["-c", "invpend-lqr", "--task", "pendulum"], "pendulum's experts: pendulum-energy"),
    ],
)
def test_a_controller_of_another_task_is_refused_in_one_line(args, message):
    done = ctrlbox("run", *args)
    assert done.returncode == 2
    assert message in done.stderr and len(done.stderr.strip().splitlines()) == 1
