"""The gymnasium environments of the Furuta tasks (ctrlbox.tasks.envs)."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from hypothesis import example, given, settings
from hypothesis import strategies as st

from ctrlbox import FurutaModel, FurutaParams
from ctrlbox.targets.safety import motor_voltage, soft_arm_limit
from ctrlbox.tasks import envs
from ctrlbox.tasks.envs import FurutaEnv
from ctrlbox.tasks.furuta import (
    HORIZON,
    STATE_BOUNDS,
    observation,
    observe,
    out_of_bounds,
    out_of_box,
    reward,
    step_reward,
)

IDS = ["ctrlbox/FurutaSwingUp-v0", "ctrlbox/FurutaStabilize-v0"]
DT = 1.0 / 250.0
UPRIGHT = np.array([0.0, np.pi, 0.0, 0.0])

# The one warning check_env may give: the ±5 V action space is not normalized to [-1, 1] (the
# task is specified in volts).
EXPECTED_WARNING = "symmetric and normalized space"


def _checker_warnings(env: gym.Env) -> list[str]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    return [str(w.message) for w in caught]


# ---------------------------------------------------------------------- registration, API
@pytest.mark.parametrize("env_id", IDS)
def test_check_env_unwrapped(env_id):
    env = gym.make(env_id)
    unexpected = [m for m in _checker_warnings(env.unwrapped) if EXPECTED_WARNING not in m]
    assert unexpected == []


@pytest.mark.parametrize("env_id", IDS)
def test_check_env_through_make(env_id):
    env = gym.make(env_id)
    messages = _checker_warnings(env)
    # Only the "env is wrapped" notice and the action-scale warning, nothing about the API.
    unexpected = [m for m in messages if EXPECTED_WARNING not in m and "unwrapped" not in m]
    assert unexpected == []
    assert env.spec.max_episode_steps == HORIZON


def test_ids_map_to_tasks():
    assert isinstance(gym.make(IDS[0]).unwrapped, FurutaEnv)
    assert gym.make(IDS[0]).unwrapped.task.name == "swingup"
    assert gym.make(IDS[1]).unwrapped.task.name == "stabilize"
    # gymnasium's "module:id" form imports the registering module itself.
    env = gym.make("ctrlbox.tasks.envs:ctrlbox/FurutaStabilize-v0")
    assert env.unwrapped.task.name == "stabilize"


def test_spaces():
    env = FurutaEnv()
    assert env.action_space == gym.spaces.Box(-5.0, 5.0, (1,), np.float32)
    assert env.observation_space.shape == (6,)
    assert env.observation_space.dtype == np.float32
    np.testing.assert_array_equal(env.observation_space.high[:4], 1.0)
    wide = FurutaEnv(params=FurutaParams().replace(voltage_limit=12.0))
    assert wide.action_space.high[0] == 12.0


def test_bad_arguments():
    with pytest.raises(ValueError, match="valid tasks"):
        FurutaEnv(task="balance")
    with pytest.raises(ValueError, match="render_mode"):
        FurutaEnv(render_mode="human")
    with pytest.raises(ValueError, match="shape"):
        FurutaEnv().reset(options={"state": [0.0, 0.0]})


def test_render_rgb_array():
    env = gym.make(IDS[0], render_mode="rgb_array")
    env.reset(seed=0)
    hanging = env.render()
    env.unwrapped.reset(options={"state": UPRIGHT})
    upright = env.render()
    assert hanging.shape == (256, 256, 3) and hanging.dtype == np.uint8
    assert not np.array_equal(hanging, upright)


# ---------------------------------------------------------------------- scalar twins == spec
finite = {"allow_nan": False, "allow_infinity": False}
states = st.tuples(
    st.floats(-3.0, 3.0, **finite),
    st.floats(-15.0, 15.0, **finite),
    st.floats(-50.0, 50.0, **finite),
    st.floats(-50.0, 50.0, **finite),
)
actions = st.floats(-20.0, 20.0, **finite)


@settings(max_examples=300, deadline=None)
@given(states, actions)
@example((0.0, math.pi, 0.0, 0.0), 0.0)
@example((0.0, -math.pi, 0.0, 0.0), 0.0)
@example((1.5, 0.0, 2.0, 0.0), 0.0)
@example((-1.5, 0.0, -2.0, 0.0), 3.0)
@example((1.0, 0.0, 2.0, 0.0), 7.0)
@example((2.0, 4 * math.pi, 30.0, 40.0), -5.0)
def test_scalar_twins_equal_spec(x, u):
    xa = np.array(x)
    # Same cost to the bit; math.exp and numpy's exp may differ in the last place.
    np.testing.assert_allclose(step_reward(*x, u, DT), reward(xa, u, DT)[0], rtol=1e-15, atol=0)
    assert motor_voltage(x[0], x[2], u) == soft_arm_limit(xa, u)[0]
    assert out_of_box(*x) == bool(out_of_bounds(xa)[0])
    # Float32 of a libm and a numpy cos/sin may differ by one float32 rounding step.
    np.testing.assert_allclose(observe(*x), observation(xa), rtol=2e-7, atol=1e-7)
    assert observe(*x).dtype == np.float32


@given(states, actions, st.floats(1.0, 24.0, **finite))
def test_scalar_limit_equals_spec_any_voltage_limit(x, u, voltage_limit):
    xa = np.array(x)
    assert motor_voltage(x[0], x[2], u, voltage_limit) == soft_arm_limit(xa, u, voltage_limit)[0]


@given(states, actions)
def test_reward_at_most_dt(x, u):
    assert 0.0 <= step_reward(*x, u, DT) <= DT


@pytest.mark.parametrize("alpha", [np.pi, -np.pi, 3 * np.pi])
def test_upright_at_rest_earns_dt(alpha):
    env = FurutaEnv(task="stabilize")
    env.reset(options={"state": [0.0, alpha, 0.0, 0.0]})
    _, r, terminated, truncated, info = env.step(np.zeros(1, np.float32))
    assert r == DT
    assert not terminated and not truncated
    assert info["voltage"] == 0.0
    # Any other action or state earns less.
    env.reset(options={"state": [0.0, alpha, 0.0, 0.0]})
    assert env.step(np.array([0.1], np.float32))[1] < DT
    env.reset(options={"state": [0.01, alpha, 0.0, 0.0]})
    assert env.step(np.zeros(1, np.float32))[1] < DT


def test_reward_uses_unclipped_action_and_prestep_state():
    env = FurutaEnv(task="stabilize")
    x0 = np.array([0.05, np.pi - 0.05, 0.1, -0.2])
    env.reset(options={"state": x0})
    _, r, _, _, info = env.step(np.array([9.0], np.float32))
    assert info["voltage"] == 5.0
    np.testing.assert_allclose(r, reward(x0, 9.0, DT)[0], rtol=1e-14)


# ---------------------------------------------------------------------- start distributions
def test_stabilize_start_distribution():
    env = FurutaEnv(task="stabilize")
    starts = np.array([env.reset(seed=s)[1]["x"] for s in range(400)])
    lo, hi = np.pi / 48, np.pi / 24
    theta, alpha_err = starts[:, 0], starts[:, 1] - np.pi
    assert np.all((np.abs(theta) >= lo) & (np.abs(theta) <= hi))
    assert np.all((np.abs(alpha_err) >= lo) & (np.abs(alpha_err) <= hi))
    assert np.any(theta > 0) and np.any(theta < 0)
    assert np.any(alpha_err > 0) and np.any(alpha_err < 0)
    np.testing.assert_array_equal(starts[:, 2:], 0.0)
    # Uniform magnitudes: they fill the interval rather than sitting at one point.
    assert np.ptp(np.abs(theta)) > 0.8 * (hi - lo)


def test_swingup_starts_near_hanging():
    env = FurutaEnv(task="swingup")
    starts = np.array([env.reset(seed=s)[1]["x"] for s in range(400)])
    assert np.all(np.abs(starts) < 0.06)  # six standard deviations
    np.testing.assert_allclose(starts.std(axis=0), 0.01, rtol=0.2)
    np.testing.assert_allclose(starts.mean(axis=0), 0.0, atol=0.003)


def test_reset_observation_matches_state():
    env = FurutaEnv(task="stabilize")
    obs, info = env.reset(seed=3)
    np.testing.assert_allclose(obs, observation(info["x"]), rtol=2e-7, atol=1e-7)
    np.testing.assert_array_equal(env.state, info["x"])


# ---------------------------------------------------------------------- episode end
@pytest.mark.parametrize("component", range(4))
def test_leaving_the_box_terminates(component):
    env = FurutaEnv()
    x = np.zeros(4)
    x[component] = 1.1 * STATE_BOUNDS[component]
    if component == 0:
        x[2] = 1.0  # moving outward past the box
    env.reset(options={"state": x})
    _, _, terminated, truncated, info = env.step(np.zeros(1, np.float32))
    assert terminated and not truncated
    assert out_of_bounds(info["x"])[0]


def test_crossing_the_box_boundary_terminates():
    env = FurutaEnv()
    # Just inside at |θ| = 1.99, moving outward at 29 rad/s: one step carries the arm past 2 rad.
    env.reset(options={"state": [1.99, 0.0, 29.0, 0.0]})
    obs, _, terminated, _, info = env.step(np.zeros(1, np.float32))
    assert terminated
    assert info["x"][0] > 2.0
    assert obs in env.observation_space  # the terminal observation is still a valid one
    env.reset(options={"state": [1.5, 0.0, -1.0, 0.0]})
    assert not env.step(np.zeros(1, np.float32))[2]


def test_truncated_exactly_at_horizon():
    env = FurutaEnv(task="swingup")  # hanging with zero input stays in the box
    env.reset(seed=0)
    action = np.zeros(1, np.float32)
    flags = [env.step(action)[2:4] for _ in range(HORIZON)]
    terminated, truncated = np.array(flags).T
    assert not terminated.any()
    assert not truncated[:-1].any() and truncated[-1]
    # Through gymnasium.make the TimeLimit wrapper agrees.
    wrapped = gym.make(IDS[0])
    wrapped.reset(seed=0)
    truncated = [wrapped.step(action)[3] for _ in range(HORIZON)]
    assert truncated.index(True) == HORIZON - 1


# ---------------------------------------------------------------------- dynamics, determinism
@pytest.mark.parametrize("integrator", ["rk4", "euler"])
def test_trajectory_equals_model_with_soft_arm_limit(integrator):
    env = FurutaEnv(task="swingup", integrator=integrator)
    model = FurutaModel(integrator=integrator)
    rng = np.random.default_rng(7)
    # A slow ±8 V square wave drives the arm beyond 1 rad, so the soft limit and the clamp act.
    t = np.arange(400)
    u_seq = (8.0 * np.sign(np.sin(2 * np.pi * t / 200)) + rng.normal(0, 0.5, t.size)).astype(
        np.float32
    )
    _, info = env.reset(seed=11)
    x = info["x"]
    limited = 0
    for u in u_seq:
        v = soft_arm_limit(x, float(u))[0]
        limited += v != np.clip(u, -5, 5)
        x_next = model.step(x, v, DT)
        obs, r, terminated, _, info = env.step(np.array([u]))
        assert info["voltage"] == v
        np.testing.assert_array_equal(info["x"], x_next)
        np.testing.assert_allclose(r, reward(x, float(u), DT)[0], rtol=1e-14)
        np.testing.assert_allclose(obs, observation(x_next), rtol=2e-7, atol=1e-7)
        assert terminated == out_of_bounds(x_next)[0]
        x = x_next
        if terminated:
            break
    assert limited > 10


def test_same_seed_same_episode():
    def episode(seed):
        env = gym.make(IDS[1])
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        out = [obs]
        for _ in range(200):
            obs, r, *_ = env.step(env.action_space.sample())
            out.append(np.append(obs, r))
        return out

    a, b, c = episode(5), episode(5), episode(6)
    for ra, rb in zip(a, b, strict=True):
        np.testing.assert_array_equal(ra, rb)
    assert not np.array_equal(a[0], c[0])


def test_returned_data_is_fresh():
    env = FurutaEnv()
    _, info0 = env.reset(seed=0)
    _, _, _, _, info1 = env.step(np.ones(1, np.float32))
    x1 = info1["x"].copy()
    env.step(np.ones(1, np.float32))
    np.testing.assert_array_equal(info1["x"], x1)  # not overwritten by the next step
    assert info0["x"] is not info1["x"]


def test_model_buffer_shared_with_model_step():
    # The env writes dt on every call, so using env.model.step with another dt in between is safe.
    env = FurutaEnv()
    env.reset(options={"state": [0.1, 0.2, 0.0, 0.0]})
    env.model.step(np.zeros(4), 0.0, 0.05)
    _, _, _, _, info = env.step(np.zeros(1, np.float32))
    np.testing.assert_array_equal(
        info["x"], FurutaModel().step(np.array([0.1, 0.2, 0.0, 0.0]), 0.0, DT)
    )


def test_module_exposes_ids():
    assert set(envs.ENV_IDS.values()) == set(IDS)
    for env_id in IDS:
        assert env_id in gym.registry
