"""The random policy (``-c random``): uniform commands in each task's action bound, an episode's
commands its own (batch size and neighbours do not move them), and on Pendulum-v1 the same return
as gymnasium's own uniform sampler, the second implementation it is checked against."""

from __future__ import annotations

import numpy as np
import pytest

from ctrlbox import registry
from ctrlbox.controllers.base import ControlContext, ControllerError
from ctrlbox.loop import simulate
from ctrlbox.model import FurutaModel
from ctrlbox.tasks import get_task


def _make(task: str, **options) -> object:
    model = None if get_task(task).is_gym else FurutaModel()
    return registry.make_controller("random", ControlContext(model=model, task=task), **options)


@pytest.mark.parametrize(
    ("task", "bound"), [("stabilize", 5.0), ("pendulum", 2.0), ("inverted-pendulum", 3.0)]
)
def test_commands_are_uniform_over_the_tasks_action_bound(task, bound):
    controller = _make(task)
    dim = get_task(task).state_dim
    controller.reset(4000)
    u = controller(np.zeros((4000, dim)))
    assert u.shape == (4000,)
    assert np.all(np.abs(u) <= bound) and np.abs(u).max() > 0.99 * bound
    # U(-b, b): mean 0, variance b²/3; 4000 draws put the sample's within a few standard errors
    assert abs(u.mean()) < 4 * bound / np.sqrt(3 * 4000)
    assert u.var() == pytest.approx(bound**2 / 3, rel=0.06)


def test_scale_narrows_the_bound_and_bad_options_are_refused():
    controller = _make("stabilize", scale="0.2")
    controller.reset(500)
    assert np.abs(controller(np.zeros((500, 4)))).max() <= 1.0
    with pytest.raises(ControllerError, match="scale"):
        _make("stabilize", scale="1.5")
    with pytest.raises(ControllerError, match="seed"):
        _make("stabilize", seed="-1")


def test_an_episodes_commands_do_not_depend_on_the_batch_or_on_other_episodes():
    task = get_task("stabilize")
    together = simulate(_make("stabilize", seed="3"), task, episodes=4, seed=0, batch_size=4)
    alone = simulate(_make("stabilize", seed="3"), task, episodes=4, seed=0, batch_size=1)
    for a, b in zip(together.episodes, alone.episodes, strict=True):
        np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_allclose(together.returns, alone.returns, rtol=0, atol=1e-12)
    other = simulate(_make("stabilize", seed="4"), task, episodes=4, seed=0, batch_size=4)
    assert not np.allclose(together.returns, other.returns)


def test_pendulum_return_matches_gymnasiums_own_uniform_sampler():
    import gymnasium as gym

    episodes = 60
    ours = simulate(_make("pendulum"), get_task("pendulum"), episodes=episodes, seed=0)
    mine = ours.returns
    env = gym.make("Pendulum-v1")
    env.action_space.seed(123)
    theirs = []
    for i in range(episodes):
        env.reset(seed=1000 + i)
        total, done = 0.0, False
        while not done:
            _, r, terminated, truncated, _ = env.step(env.action_space.sample())
            total, done = total + r, terminated or truncated
        theirs.append(total)
    env.close()
    theirs = np.array(theirs)
    se = np.sqrt(mine.var(ddof=1) / episodes + theirs.var(ddof=1) / episodes)
    assert -1500 < mine.mean() < -900  # a random torque neither swings up nor holds
    assert abs(mine.mean() - theirs.mean()) < 3.5 * se, (mine.mean(), theirs.mean(), se)


def test_reset_before_a_batch_is_required():
    controller = _make("stabilize")
    controller.reset(2)
    with pytest.raises(ControllerError, match="reset"):
        controller(np.zeros((3, 4)))


@pytest.mark.parametrize("task", ["stabilize", "swingup", "pendulum", "inverted-pendulum"])
def test_each_tasks_random_return_is_what_the_random_policy_returns(task):
    """The floor of TQ written on each task is measured again here: 100 episodes of the random
    policy (other command seeds than the constant's) within 3.5 standard errors of it, and TQ is
    0 there and 1 at the task's most."""
    spec = get_task(task)
    run = simulate(_make(task, seed="7"), spec, episodes=100, seed=1)
    se = run.returns.std(ddof=1) / np.sqrt(100)
    assert abs(run.returns.mean() - spec.random_return) < 3.5 * se + 1e-4, (run.returns.mean(), se)
    assert spec.trajectory_quality(spec.random_return) == pytest.approx(0.0)
    assert spec.trajectory_quality(spec.max_return) == pytest.approx(1.0)
