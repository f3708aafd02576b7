"""The progress helper's plain lines (stderr not a terminal), on a clock the test moves."""

from __future__ import annotations

import pytest

from ctrlbox import console


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def clock(monkeypatch):
    c = Clock()
    monkeypatch.setattr(console.time, "monotonic", c)
    monkeypatch.delenv(console.PROGRESS_EVERY_ENV, raising=False)
    return c


def lines_of(capsys, label: str) -> list[str]:
    return [x for x in capsys.readouterr().err.splitlines() if x.startswith(label + ":")]


def test_a_paced_bar_prints_every_ten_seconds_with_the_epochs_and_the_runs_time_left(clock, capsys):
    # 2 epochs of 1000 steps at 5 steps/s: an epoch is 200 s, the run 400 s.
    with console.progress_bar(
        "training", 2000, fields={"loss": ".3f"}, every_s=10.0, rate="steps", part=("epoch", 1000)
    ) as update:
        clock.now += 3.0  # loading the dataset: not the training's pace
        for step in range(1, 2001):
            clock.now += 0.2
            update(step, loss=0.5)
    lines = lines_of(capsys, "training")
    # 400 s of steps: a line each 10 s (the 10 % marks fall on them), never one a step
    assert 35 <= len(lines) <= 45, len(lines)
    first = lines[0]
    assert first.startswith("training: 2% (51/2000), epoch 1/2 at 51/1000, 5 steps/s")
    assert "loss 0.500" in first
    assert "epoch ~3 min 10 s left" in first and "run ~6 min 30 s left" in first
    assert any(x.startswith("training: 75% (1500/2000), epoch 2/2 at 500/1000") for x in lines)
    assert lines[-1].startswith("training: 100% (2000/2000)")
    assert lines[-1].endswith("epoch ~0 s left, run ~0 s left")


def test_a_resumed_run_measures_its_pace_from_where_it_resumed(clock, capsys):
    with console.progress_bar("training", 100, every_s=5.0, rate="steps") as update:
        for step in range(61, 101):  # resumed at step 60: 40 steps, one a second
            clock.now += 1.0
            update(step)
    lines = lines_of(capsys, "training")
    assert lines[0].startswith("training: 65% (65/100), 1 steps/s"), lines[0]
    assert lines[0].endswith("~35 s left")


def test_the_environment_sets_how_often_and_short_jobs_print_nothing(clock, capsys, monkeypatch):
    monkeypatch.setenv(console.PROGRESS_EVERY_ENV, "60")
    with console.progress_bar("PPO timesteps", 10_000, every_s=10.0, rate="steps") as update:
        for n in range(100, 10_001, 100):  # 100 s, 100 steps/s
            clock.now += 1.0
            update(n)
    lines = lines_of(capsys, "PPO timesteps")
    # a line each 10 % (a 10 s apart) plus none for the 60 s: ten lines, all with a rate
    assert len(lines) == 10 and all("100 steps/s" in x for x in lines), lines
    with console.progress_bar("quick", 10, every_s=10.0, rate="steps") as update:
        for n in range(1, 11):
            clock.now += 0.1  # a second in all: under the quiet time
            update(n)
    assert lines_of(capsys, "quick") == []


def test_a_bar_without_the_new_options_prints_as_before(clock, capsys):
    with console.progress_bar("episodes", 100) as update:
        for n in range(1, 101):
            clock.now += 1.0
            update(n)
    lines = lines_of(capsys, "episodes")
    assert lines[0] == "episodes: 10% (10/100), 10 s, ~90 s left"
    assert len(lines) == 10


def test_durations_read_as_a_person_reads_them():
    assert console.duration(42.4) == "42 s"
    assert console.duration(425) == "7 min 05 s"
    assert console.duration(7380) == "2 h 03 min"
    assert console.duration(float("inf")) == "?"
