"""What the simulated encoders read: ``EpisodeResult.measured`` and ``/measured/*`` in a recording.

The reference is the encoder itself, written out here: an angle ``x`` reads
``round(x · counts / 2π) · 2π / counts`` (plus Gaussian noise in counts before the rounding).
"""

from __future__ import annotations

import numpy as np
import pytest
from clitools import ctrlbox

from ctrlbox import FurutaModel
from ctrlbox.controllers import ControlContext
from ctrlbox.loop import LoopConfig, run
from ctrlbox.model import FurutaParams
from ctrlbox.recording import Recorder, read_scalars
from ctrlbox.registry import make_controller
from ctrlbox.results import EpisodeResult
from ctrlbox.targets import SensorModel, TargetConfig
from ctrlbox.targets.sim import SimTarget
from ctrlbox.tasks import get_task

DT = 0.004
MODEL = FurutaModel()
COUNTS = 2048
STEP = 2 * np.pi / COUNTS  # one encoder count, rad


def on_grid(x: np.ndarray) -> np.ndarray:
    """The encoder's reading of the angles ``x`` without noise (the independent reference)."""
    return np.round(x * COUNTS / (2 * np.pi)) * 2 * np.pi / COUNTS


def run_swingups(sensor: SensorModel | None, episodes: int = 2, seed: int = 1):
    """Energy swing-ups with an LQR handover: both angles sweep many counts."""
    target = SimTarget(MODEL, DT, TargetConfig(sensor_model=sensor, seed=seed))
    ctrl = make_controller("energy+lqr", ControlContext(model=MODEL, dt=DT))
    cfg = LoopConfig(episodes=episodes, batch_size=episodes, seed=seed)
    return run(target, ctrl, get_task("swingup"), cfg)


def test_without_noise_the_measured_angles_are_the_true_ones_rounded_to_the_grid():
    sensor = SensorModel(counts_per_rev=COUNTS, noise_counts=0.0, latency_steps=1)
    result = run_swingups(sensor)
    for ep in result.episodes:
        assert ep.measured.shape == (ep.steps, 2)
        # Of the current state (before the latency delay), bit for bit the rounding formula.
        np.testing.assert_array_equal(ep.measured, on_grid(ep.states[:-1, :2]))
        assert np.ptp(ep.measured[:, 1]) > 100 * STEP  # the pendulum swung: many counts seen


def test_with_noise_the_error_has_the_noise_and_quantization_spread_and_no_bias():
    sigma = 0.5
    sensor = SensorModel(counts_per_rev=COUNTS, noise_counts=sigma, latency_steps=1)
    result = run_swingups(sensor, episodes=2)
    error = np.concatenate([(ep.measured - ep.states[:-1, :2]) / STEP for ep in result.episodes])
    assert error.size >= 4000
    assert not np.array_equal(
        np.concatenate([ep.measured for ep in result.episodes]),
        np.concatenate([on_grid(ep.states[:-1, :2]) for ep in result.episodes]),
    )
    # Still on the grid: a whole number of counts.
    counts = np.concatenate([ep.measured for ep in result.episodes]) / STEP
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)
    std = float(np.std(error))
    # Gaussian noise of 0.5 counts, then the rounding's uniform ±0.5 count: sqrt(σ² + 1/12).
    assert std == pytest.approx(sigma, rel=0.2)
    assert std == pytest.approx(np.sqrt(sigma**2 + 1 / 12), rel=0.1)
    assert abs(float(np.mean(error))) < 0.05


def test_without_a_sensor_model_nothing_is_measured():
    result = run_swingups(None, episodes=1)
    (ep,) = result.episodes
    assert ep.measured.shape == (0, 2)
    assert SimTarget(MODEL, DT).measured() is None


def test_the_target_measures_the_current_state_not_the_delayed_one():
    sensor = SensorModel(counts_per_rev=COUNTS, noise_counts=0.0, latency_steps=3)
    target = SimTarget(MODEL, DT, TargetConfig(sensor_model=sensor))
    x0 = np.array([[0.1, 0.5, 0.0, 8.0]])
    target.reset(x0)
    np.testing.assert_array_equal(target.measured(), on_grid(x0[:, :2]))
    target.read()
    for _ in range(5):
        _, state, _ = target.step(np.array([1.0]))
        estimate = target.read()
        now = state[:, :2]
        np.testing.assert_array_equal(target.measured(), on_grid(now))
    # The estimator, three periods behind, still lags the fast-swinging pendulum.
    assert abs(estimate[0, 1] - now[0, 1]) > 10 * STEP


def test_a_recorded_episode_logs_its_measured_angles_and_checks_their_shape(tmp_path):
    T = 50
    rng = np.random.default_rng(0)
    states = rng.normal(size=(T + 1, 4))
    measured = on_grid(states[:-1, :2])
    ep = EpisodeResult(
        states=states,
        estimates=states[:-1],
        actions=np.zeros(T),
        applied=np.zeros(T),
        rewards=np.zeros(T),
        modes=np.zeros(T, dtype=int),
        mode_names=("c",),
        dt=DT,
        measured=measured,
    )
    path = tmp_path / "m.rrd"
    with Recorder(path) as rec:
        rec.log_episode(0, ep, 0)
    for k, name in enumerate(("theta", "alpha")):
        steps, got = read_scalars(path, f"/measured/{name}")
        np.testing.assert_array_equal(steps, np.arange(T))
        np.testing.assert_array_equal(got, measured[:, k])
    bad = EpisodeResult(
        states, states[:-1], ep.actions, ep.applied, ep.rewards, ep.modes, ("c",), dt=DT,
        measured=measured[:-1],
    )  # fmt: skip
    with Recorder(tmp_path / "bad.rrd") as rec, pytest.raises(ValueError, match="measured"):
        rec.log_episode(0, bad, 0)
    # An episode without measured angles logs none (and needs none).
    plain = EpisodeResult(states, states[:-1], *[ep.actions] * 3, ep.modes, ("c",), dt=DT)
    path = tmp_path / "plain.rrd"
    with Recorder(path) as rec:
        rec.log_episode(0, plain, 0)
    with pytest.raises(ValueError, match="/measured/alpha"):
        read_scalars(path, "/measured/alpha")


def test_run_records_what_the_encoders_read(tmp_path):
    rrd = tmp_path / "run.rrd"
    p = ctrlbox(
        "run", "-c", "pd", "--task", "swingup", "--sensor-model", "--sensor-noise", "0.5",
        "--record", str(rrd), "--duration", "1",
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    steps, measured = read_scalars(rrd, "/measured/alpha")
    state_steps, true = read_scalars(rrd, "/state/alpha")
    np.testing.assert_array_equal(steps, np.arange(250))  # one row per step of the 1 s
    np.testing.assert_array_equal(state_steps, steps)
    step = 2 * np.pi / FurutaParams().encoder_counts
    counts = measured / step
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)  # on the encoder grid
    # Within the noise of the true angle (0.5 counts, plus half a count of rounding): 5 sigma.
    assert np.max(np.abs(measured - true)) <= (0.5 + 5 * 0.5) * step
    # /state is the true state, off the grid, and not what the encoders read.
    assert not np.allclose(true / step, np.round(true / step), atol=1e-6)
    assert not np.array_equal(measured, true)
    _, theta = read_scalars(rrd, "/measured/theta")
    assert len(theta) == 250
