"""The hw target runs an episode's control loop at a real-time priority where the system allows
it, and puts the normal scheduler back when it stops (after the zero command); where it is not
allowed the run goes on at normal priority and says so in its stats. The scheduler calls are
recorded, not made: the test process itself never becomes real-time."""

from __future__ import annotations

import os

import numpy as np
import pytest

from ctrlbox.hw.target import HwTarget
from ctrlbox.model import FurutaModel
from ctrlbox.targets.base import TargetConfig

pytestmark = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux only")


class Scheduler:
    """Stands in for os.sched_setscheduler; ``allowed=False`` refuses like an unprivileged user."""

    def __init__(self, allowed: bool) -> None:
        self.allowed, self.calls = allowed, []

    def __call__(self, pid, policy, param):
        if not self.allowed and policy == os.SCHED_FIFO:
            raise PermissionError(1, "Operation not permitted")
        self.calls.append((pid, policy, param.sched_priority))


def _target(emulator, **options):
    config = {"zero": "device", "tlog": "none", **{k: str(v) for k, v in options.items()}}
    config["port"] = str(emulator.link_path)
    return HwTarget(FurutaModel(), 1 / 250, TargetConfig(options=config))


@pytest.mark.emulator_args("--initial", "upright")
def test_an_episode_runs_at_real_time_priority_and_stop_puts_the_normal_one_back(
    emulator, monkeypatch
):
    sched = Scheduler(allowed=True)
    monkeypatch.setattr(os, "sched_setscheduler", sched)
    normal = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    target = _target(emulator, priority=10)
    try:
        assert sched.calls == []  # connecting is not the episode
        target.reset(np.zeros((1, 4)))
        assert sched.calls == [(0, os.SCHED_FIFO, 10)]
        target.step(np.zeros(1))
        sent = target.hw.commands
        target.stop()
        assert target.hw.commands == sent + 1  # the zero command first
        assert sched.calls[1:] == [(0, *normal)]
        assert target.stats()["priority"] == 10
        target.stop()  # a second stop has nothing more to put back
        assert len(sched.calls) == 2
    finally:
        target.close()


@pytest.mark.emulator_args("--initial", "upright")
def test_where_real_time_is_not_allowed_the_episode_runs_at_normal_priority(emulator, monkeypatch):
    sched = Scheduler(allowed=False)
    monkeypatch.setattr(os, "sched_setscheduler", sched)
    target = _target(emulator, priority=10)
    try:
        target.reset(np.zeros((1, 4)))
        target.read()
        target.step(np.zeros(1))
        target.stop()
        assert sched.calls == [] and target.stats()["priority"] == 0
    finally:
        target.close()


@pytest.mark.emulator_args("--initial", "upright")
def test_by_default_the_scheduler_is_left_alone(emulator, monkeypatch):
    sched = Scheduler(allowed=True)
    monkeypatch.setattr(os, "sched_setscheduler", sched)
    target = _target(emulator)
    try:
        target.reset(np.zeros((1, 4)))
        target.stop()
        assert sched.calls == [] and target.stats()["priority"] == 0
    finally:
        target.close()
