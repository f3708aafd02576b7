"""The control loop on the simulated target: task returns, batching, exit paths."""

import time

import numpy as np
import pytest
from slowcontroller import Sleepy

from ctrlbox import FurutaModel
from ctrlbox.controllers import ControlContext
from ctrlbox.loop import LoopConfig, run
from ctrlbox.registry import make_controller
from ctrlbox.targets import SensorModel, TargetConfig
from ctrlbox.targets.sim import SimTarget
from ctrlbox.tasks import get_task

DT = 0.004
MODEL = FurutaModel()
CTX = ControlContext(model=MODEL, dt=DT)


def run_sim(name, task, episodes=30, seed=0, batch_size=1, sensor=None, **kw):
    target = SimTarget(MODEL, DT, TargetConfig(sensor_model=sensor, seed=seed))
    cfg = LoopConfig(episodes=episodes, seed=seed, batch_size=batch_size, **kw)
    return run(target, make_controller(name, CTX), get_task(task), cfg)


@pytest.mark.parametrize("name", ["lqr", "pd"])
def test_stabilizers_hold_upright(name):
    result = run_sim(name, "stabilize", batch_size=30)
    s = result.summary()
    assert s["return_mean"] >= 5.9
    assert not any(s["terminated"])
    assert s["steps"] == [1500] * 30


@pytest.mark.parametrize("stabilizer", ["lqr", "pd"])
def test_energy_swingup_with_handover(stabilizer):
    result = run_sim(f"energy+{stabilizer}", "swingup", batch_size=30)
    s = result.summary()
    assert s["return_mean"] >= 5.0
    assert not any(s["terminated"])
    # Every episode hands over once, after the swing-up (about 1 s), and stays upright.
    for ep in result.episodes:
        assert len(ep.switches) == 1
        step, frm, to = ep.switches[0]
        assert (frm, to) == ("energy", stabilizer) and 100 < step < 500
        final = ep.states[-1]
        assert abs(np.mod(final[1], 2 * np.pi) - np.pi) < 0.05
        assert np.all(ep.modes[step:] == 1) and np.all(ep.modes[:step] == 0)


def test_batched_run_equals_sequential_run():
    seq = run_sim("energy+lqr", "swingup", episodes=4, seed=3)
    bat = run_sim("energy+lqr", "swingup", episodes=4, seed=3, batch_size=4)
    np.testing.assert_allclose(seq.returns, bat.returns, rtol=1e-12)
    for a, b in zip(seq.episodes, bat.episodes, strict=True):
        np.testing.assert_allclose(a.states, b.states, rtol=1e-10, atol=1e-12)
        assert a.switches == b.switches


def test_returns_are_the_sum_of_rewards_of_the_recorded_trajectory():
    from ctrlbox.tasks import reward

    ep = run_sim("energy+lqr", "swingup", episodes=1).episodes[0]
    np.testing.assert_allclose(ep.rewards, reward(ep.states[:-1], ep.actions, DT), rtol=1e-12)
    # Without a sensor model the controller saw the true state, and the motor got the clamp.
    np.testing.assert_array_equal(ep.estimates, ep.states[:-1])
    assert np.max(np.abs(ep.applied)) <= 5.0
    assert np.max(np.abs(ep.actions)) > 5.0


class ConstantController:
    name = "constant"

    def __init__(self, volts):
        self.volts = volts

    def reset(self, batch_size=1):
        pass

    def __call__(self, x, reward=None):
        return np.full(len(x), self.volts)


def test_termination_ends_the_episode_and_counts_no_later_reward():
    from ctrlbox.tasks.furuta import furuta_task

    # The arm starts just inside the rate bound (30 rad/s) and is driven outward.
    def fast_arm(rng, n):
        return np.tile([0.0, 0.0, 29.0, 0.0], (n, 1)) + rng.uniform(0, 0.5, (n, 4))

    task = furuta_task("fast-arm", "leaves the box", fast_arm)
    result = run(SimTarget(MODEL, DT), ConstantController(5.0), task, LoopConfig(episodes=3))
    for ep in result.episodes:
        assert ep.terminated and 1 <= ep.steps < 100
        assert len(ep.rewards) == ep.steps
        assert np.any(np.abs(ep.states[-1]) > [2.0, 4 * np.pi, 30.0, 40.0])
        assert np.all(np.abs(ep.states[-2]) <= [2.0, 4 * np.pi, 30.0, 40.0])


class RecordingTarget(SimTarget):
    """A simulated target that logs every command that reaches it and every stop."""

    def __init__(self):
        super().__init__(MODEL, DT)
        self.log = []

    def write(self, u):
        self.log.append(("write", float(u[0])))
        return super().write(u)

    def stop(self):
        self.log.append(("stop", 0.0))
        super().stop()


class FailingController(ConstantController):
    def __init__(self, exc, at_step):
        super().__init__(2.0)
        self.exc, self.at_step, self.calls = exc, at_step, 0

    def __call__(self, x, reward=None):
        self.calls += 1
        if self.calls > self.at_step:
            raise self.exc
        return super().__call__(x, reward)


def test_zero_command_on_normal_end():
    target = RecordingTarget()
    run(target, ConstantController(1.0), get_task("stabilize"), LoopConfig(horizon=20))
    assert target.log[-1] == ("stop", 0.0)
    assert sum(1 for kind, _ in target.log if kind == "write") == 20


def test_zero_command_when_the_controller_raises():
    target = RecordingTarget()
    with pytest.raises(RuntimeError, match="boom"):
        run(target, FailingController(RuntimeError("boom"), 10), get_task("stabilize"))
    assert target.log[-1] == ("stop", 0.0)
    assert sum(1 for kind, _ in target.log if kind == "write") == 10


def test_ctrl_c_stops_the_motor_and_returns_the_partial_run():
    target = RecordingTarget()
    result = run(
        target,
        FailingController(KeyboardInterrupt(), 50),
        get_task("stabilize"),
        LoopConfig(episodes=3),
    )
    assert result.stop_reason == "interrupted"
    assert target.log[-1] == ("stop", 0.0)
    assert len(result.episodes) == 1 and result.episodes[0].steps == 50


def test_realtime_pacing_keeps_the_control_period():
    target = SimTarget(MODEL, DT)
    start = time.perf_counter()
    result = run(
        target,
        make_controller("lqr", CTX),
        get_task("stabilize"),
        LoopConfig(horizon=100, realtime=True),
    )
    elapsed = time.perf_counter() - start
    # 100 periods of 4 ms: never faster than real time.
    assert elapsed >= 99 * DT
    assert result.episodes[0].steps == 100
    # Step k starts no earlier than k periods after the first (ticks are on an absolute grid).
    periods = result.episodes[0].period_us[1:]
    assert len(periods) == 99
    # (50 µs: step 0 itself starts a few µs after its tick, the anchor of the grid.)
    assert np.all(np.cumsum(periods) >= np.arange(1, 100) * DT * 1e6 - 50.0)
    assert result.summary()["jitter_us"]["p50"] >= 0
    assert run_sim("lqr", "stabilize", episodes=1).summary()["jitter_us"] is None


def test_sensor_model_quantizes_and_delays_what_the_controller_sees():
    sensor = SensorModel(latency_steps=2, estimator="diff")
    ep = run_sim("energy+lqr", "swingup", episodes=1, sensor=sensor).episodes[0]
    q = 2 * np.pi / 2048
    angles = ep.estimates[:, :2]
    np.testing.assert_allclose(angles / q, np.round(angles / q), atol=1e-9)
    # The estimate at step t is the quantized angle of step t - 2.
    true = ep.states[:-1, :2]
    np.testing.assert_allclose(angles[10:], np.round(true[8:-2] / q) * q, atol=1e-12)


@pytest.mark.parametrize("stabilizer", ["lqr", "pd"])
def test_swingup_with_sensor_model_and_kalman_filter(stabilizer):
    sensor = SensorModel(noise_counts=0.5, latency_steps=1, estimator="kalman")
    s = run_sim(f"energy+{stabilizer}", "swingup", episodes=10, sensor=sensor).summary()
    assert s["return_mean"] >= 5.0
    assert not any(s["terminated"])


class FailingTarget(RecordingTarget):
    """Loses its link after some reads, as a rig whose cable is pulled."""

    def __init__(self, fail_at):
        super().__init__()
        self.fail_at, self.reads = fail_at, 0

    def read(self):
        from ctrlbox.targets import TargetError

        self.reads += 1
        if self.reads > self.fail_at:
            raise TargetError("link lost")
        return super().read()

    def stats(self):
        return {"reads": self.reads}


def test_a_target_error_stops_the_motor_and_keeps_the_partial_run():
    target = FailingTarget(30)
    result = run(target, ConstantController(1.0), get_task("stabilize"), LoopConfig(episodes=2))
    assert result.stop_reason == "target stopped: link lost"
    assert target.log[-1] == ("stop", 0.0)
    assert len(result.episodes) == 1
    # 30 good reads: the first estimate and 29 steps'; the 30th step's read failed, so that step
    # (its command sent, its state never estimated) is not kept.
    assert result.episodes[0].steps == 29 and result.episodes[0].terminated
    assert result.summary()["target_stats"] == {"reads": 31}


def test_a_slow_controller_on_the_real_time_sim_is_counted_and_warned_about():
    from ctrlbox.loop import overrun_share, overrun_warning

    target = SimTarget(MODEL, DT, TargetConfig())
    result = run(
        target, Sleepy(1.5 * DT), get_task("stabilize"), LoopConfig(realtime=True, horizon=25)
    )
    assert overrun_share(result) == 1.0
    warning = overrun_warning(result, Sleepy(0))
    assert warning.startswith("100.0% of the steps computed longer than the 4 ms period")
    assert "fewer background jobs" in warning
    # Unpaced, the share is still counted, but nothing is said: no real time was promised.
    target = SimTarget(MODEL, DT, TargetConfig())
    unpaced = run(target, Sleepy(1.5 * DT), get_task("stabilize"), LoopConfig(horizon=10))
    assert overrun_share(unpaced) == 1.0 and overrun_warning(unpaced) is None


def test_fit_realtime_reaches_the_controllers_a_handover_wraps():
    from ctrlbox.controllers.handover import HandoverSupervisor, TimedHandover
    from ctrlbox.loop import fit_realtime

    class Measured(Sleepy):
        """A controller that measured itself: fit_period says what it did."""

        def fit_period(self, dt: float) -> str:
            return f"fitted {dt * 1e3:g} ms"

    lqr = make_controller("lqr", CTX)
    wrapped = TimedHandover(HandoverSupervisor(Measured(0), lqr), Measured(0), 10)
    assert fit_realtime(wrapped, DT) == ["fitted 4 ms", "fitted 4 ms"]
    assert fit_realtime(lqr, DT) == []
