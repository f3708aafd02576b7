"""A real-time run keeps the objects that existed before it out of the garbage collector's reach
(``gc.freeze``), and gives them back on every exit path; other runs leave the collector alone."""

import contextlib
import gc

import numpy as np
import pytest

from ctrlbox import FurutaModel
from ctrlbox.loop import LoopConfig, run
from ctrlbox.targets.sim import SimTarget
from ctrlbox.tasks import get_task

DT = 0.004
MODEL = FurutaModel()


class Watching:
    """Zero volts; records the collector's frozen count at each step, raises at ``fail_at``."""

    name = "watching"

    def __init__(self, fail_at=None, exc=None):
        self.frozen, self.fail_at, self.exc = [], fail_at, exc

    def reset(self, batch_size=1):
        pass

    def __call__(self, x, reward=None):
        self.frozen.append(gc.get_freeze_count())
        if self.fail_at is not None and len(self.frozen) > self.fail_at:
            raise self.exc
        return np.zeros(len(x))


class Stops(SimTarget):
    def __init__(self):
        super().__init__(MODEL, DT)
        self.stops = 0

    def stop(self):
        self.stops += 1
        super().stop()


@pytest.fixture(autouse=True)
def unfrozen():
    assert gc.get_freeze_count() == 0
    yield
    gc.unfreeze()


def test_a_real_time_run_freezes_what_exists_and_unfreezes_after():
    ctrl = Watching()
    run(Stops(), ctrl, get_task("stabilize"), LoopConfig(horizon=5, realtime=True))
    assert min(ctrl.frozen) > 1000  # the libraries and this test's objects, frozen
    assert gc.get_freeze_count() == 0


@pytest.mark.parametrize("exc", [RuntimeError("boom"), KeyboardInterrupt()])
def test_a_real_time_run_that_fails_unfreezes_and_stops_the_motor(exc):
    target, ctrl = Stops(), Watching(fail_at=3, exc=exc)
    with contextlib.suppress(RuntimeError):  # the controller's; Ctrl-C ends the run instead
        run(target, ctrl, get_task("stabilize"), LoopConfig(horizon=10, realtime=True))
    assert min(ctrl.frozen) > 1000
    assert gc.get_freeze_count() == 0 and target.stops >= 1


def test_a_run_that_is_not_real_time_leaves_the_collector_alone():
    ctrl = Watching()
    run(Stops(), ctrl, get_task("stabilize"), LoopConfig(horizon=5))
    assert ctrl.frozen == [0] * 5
