"""The learned controller's fast paths against the straightforward computation they replace.

The Furuta observation is computed in the adapter (into a reused buffer, with math's cos/sin for
one episode) instead of through the task; it must be the task's observation, bit for bit. The
streaming step through ONNX Runtime runs on IO bindings with the carried state alternating
between two buffers; torch's own streaming step is the reference.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from policytools import controller_on as _controller
from policytools import save_small as _save

from ctrlbox.tasks import get_task
from ctrlbox.tasks.task import Task


@pytest.mark.parametrize("batch", [1, 3])
def test_the_furuta_observation_skips_the_task_and_equals_its_observation(
    tmp_path, monkeypatch, batch
):
    ctrl = _controller(_save(tmp_path / "bc", "bc", K=4), "bc")
    ctrl.reset(batch)
    calls = []
    observation = Task.observation

    def counted(self, x):
        calls.append(x)
        return observation(self, x)

    monkeypatch.setattr(Task, "observation", counted)
    task = get_task("stabilize")
    rng = np.random.default_rng(0)
    for _ in range(300):
        # angles far outside (-π, π] and large rates too: the observation wraps nothing itself
        x = rng.standard_normal((batch, 4)) * np.array([3.0, 10.0, 20.0, 40.0])
        ctrl(x, np.zeros(batch))
        want = ctrl.norm.states(observation(task, x))  # the task's, normalized
        np.testing.assert_array_equal(ctrl._states[:, -1], want)
    assert calls == []  # the fast path was taken: the task's observation was never asked for


def test_a_task_with_an_observation_of_its_own_goes_through_the_task(tmp_path):
    # The fast path is the Furuta observation only: a task that maps states otherwise is asked.
    ctrl = _controller(_save(tmp_path / "bc", "bc", K=4), "bc")
    seen = []

    def observe(x):
        seen.append(x)
        return np.full((np.atleast_2d(x).shape[0], 6), 0.5, np.float32)

    ctrl.task = dataclasses.replace(ctrl.task, observe=observe)
    ctrl.reset(1)
    ctrl(np.zeros((1, 4)), None)
    assert len(seen) == 1
    want = ctrl.norm.states(np.full((1, 6), 0.5, np.float32))
    np.testing.assert_array_equal(ctrl._states[:, -1], want)


def _run(ctrl, xs, rewards):
    out, prev = [], None
    for x, r in zip(xs, rewards, strict=True):
        out.append(ctrl(x, prev))
        prev = r
    return np.array(out)


@pytest.mark.parametrize("timestep_init", ["none", 0.02])
@pytest.mark.parametrize("zero_action_inputs", [False, True])
def test_the_bound_onnx_streaming_step_gives_torchs_actions_over_episodes(
    tmp_path, timestep_init, zero_action_inputs
):
    folder = _save(tmp_path / "d", "dlstm", K=4, timestep_init=timestep_init)
    rng = np.random.default_rng(1)
    xs = [np.array([[0.05, np.pi - 0.05, 0.1, -0.1]]) + 0.3 * rng.standard_normal((1, 4))
          for _ in range(25)]  # fmt: skip
    rewards = [rng.uniform(0.0, 0.004, 1) for _ in xs]
    options = {"streaming": True, "zero_action_inputs": zero_action_inputs}
    want = _run(_controller(folder, "dlstm", **options), xs, rewards)
    ctrl = _controller(folder, "dlstm", runtime="onnx", **options)
    for _ in range(3):  # every episode from zero state: the first step included (two tokens)
        ctrl.reset(1)
        got = _run(ctrl, xs, rewards)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
    # the carried state is torch's too
    torch_ctrl = _controller(folder, "dlstm", **options)
    _run(torch_ctrl, xs, rewards)
    for mine, ref in zip(ctrl._hc, torch_ctrl._hc, strict=True):
        np.testing.assert_allclose(mine, ref.numpy(), rtol=0, atol=1e-5)


def test_the_input_check_is_skipped_only_for_a_state_batch_of_the_right_width(tmp_path):
    """The loop's (B, 4) float states go straight to the policy; anything else goes through the
    task's check: a vector is read as one state, a wrong width or a ragged list is refused in
    one line, and an int array acts as the same floats."""
    from ctrlbox.controllers.base import ControllerError

    ctrl = _controller(_save(tmp_path / "bc", "bc", K=4), "bc")
    ctrl.reset(1)
    x = np.array([[0.1, 3.0, 0.0, 0.2]])
    want = ctrl(x)
    ctrl.reset(1)
    np.testing.assert_array_equal(ctrl([0.1, 3.0, 0.0, 0.2]), want)  # a list, one state
    for bad in (np.zeros((1, 3)), np.zeros((1, 2, 4)), [[0.0, 1.0], [2.0]]):
        ctrl.reset(1)
        with pytest.raises((ControllerError, ValueError)) as refused:
            ctrl(bad)
        assert "shape" in str(refused.value) or "inhomogeneous" in str(refused.value)
    ctrl.reset(1)
    as_ints = ctrl(np.array([[0, 3, 0, 1]]))
    ctrl.reset(1)
    np.testing.assert_array_equal(as_ints, ctrl(np.array([[0.0, 3.0, 0.0, 1.0]])))
