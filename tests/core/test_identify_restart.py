"""A fit whose first start stalls is restarted from a fit of the log's first part.

The slow test is the case that made the rule: seed 58 of the coverage study (`make
identify-coverage`), a 20 s PRBS of the weak-motor rig through noisy encoders, on which the fit
from the ``paper`` preset stalls at a cost thousands of times the converged one at any budget.
The truth is the parameter file the simulation ran on. The fast tests pin the rule itself on a
short simulated log: when it restarts, from what, within which budget, and when it does not.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from clitools import ctrlbox

from ctrlbox.identify import fit as fitting
from ctrlbox.identify.logs import Segment, read_logs
from ctrlbox.model import FurutaModel, FurutaParams

DT = 0.004
STEP = 2 * math.pi / 2048
TRUTH = FurutaParams().replace(km=0.036, Dr=0.0004)


@pytest.fixture(scope="module")
def log() -> Segment:
    rng = np.random.default_rng(5)
    n = 1200
    u = np.repeat(rng.choice([-1.5, 1.5], size=n // 10 + 1), 10)[:n]
    x = FurutaModel(TRUTH).rollout(np.zeros(4), u[None, : n - 1], DT)[0]
    angles = np.round(x[:, :2] / STEP + rng.normal(0.0, 0.5, size=(n, 2))) * STEP
    return Segment(angles[:, 0], angles[:, 1], u, DT, "prbs")


class Spy:
    """Stands in for one start (``fit._fit``): runs the real one and records what it was given;
    the starts named in ``stall`` are reported as stalled (not converged)."""

    def __init__(self, stall: set[int]) -> None:
        self.calls: list[dict] = []
        self.stall = stall
        self.real = fitting._fit

    def __call__(self, segments, base, **options):
        result = self.real(segments, base, **options)
        if len(self.calls) in self.stall:
            result = dataclasses.replace(result, success=False)
        self.calls.append(
            dict(samples=[s.samples for s in segments], base=base, result=result, **options)
        )
        return result


def test_a_stalled_start_is_restarted_from_a_fit_of_the_first_quarter(log, monkeypatch):
    spy = Spy(stall={0})
    monkeypatch.setattr(fitting, "_fit", spy)
    result = fitting.fit([log], max_iter=200)
    first, head, again = spy.calls
    assert first["samples"] == [1200] and first["base"] is None
    assert head["samples"] == [300] and head["base"] is None  # 25 % of it, from the same guess
    assert again["samples"] == [1200] and again["base"] == head["result"].params
    # the three starts share the one budget
    assert head["max_iter"] == (200 - first["result"].iterations) // 2
    total = sum(c["result"].iterations for c in spy.calls)
    assert again["max_iter"] == 200 - first["result"].iterations - head["result"].iterations
    assert result.restarted and result.success and result.iterations == total
    assert np.array_equal(result.estimate, again["result"].estimate)
    i = result.names.index("km")
    assert abs(result.estimate[i] - TRUTH.km) < 3 * result.std[i]


def test_a_converged_start_is_not_restarted(log, monkeypatch):
    spy = Spy(stall=set())
    monkeypatch.setattr(fitting, "_fit", spy)
    result = fitting.fit([log])
    assert len(spy.calls) == 1 and not result.restarted and result.success


def test_a_restart_whose_first_part_also_stalls_reports_the_first_start(log, monkeypatch):
    spy = Spy(stall={0, 1})
    monkeypatch.setattr(fitting, "_fit", spy)
    result = fitting.fit([log])
    assert len(spy.calls) == 2
    assert not result.success and not result.restarted
    assert np.array_equal(result.estimate, spy.calls[0]["result"].estimate)
    assert result.iterations == sum(c["result"].iterations for c in spy.calls)


def test_a_log_too_short_to_cut_is_not_restarted(log, monkeypatch):
    short = dataclasses.replace(
        log, theta=log.theta[:240], alpha=log.alpha[:240], voltage=log.voltage[:240]
    )
    spy = Spy(stall={0})
    monkeypatch.setattr(fitting, "_fit", spy)
    result = fitting.fit([short])
    assert len(spy.calls) == 1 and not result.success  # under RESTART_MIN samples: no first part


@pytest.mark.slow
def test_the_coverage_study_s_stalled_excitation_now_fits(tmp_path):
    truth = FurutaParams().replace(km=0.028, Dr=0.0005)  # the weak-motor rig
    (tmp_path / "truth.toml").write_text(truth.to_toml())
    p = ctrlbox(
        "excite", "--signal", "prbs", "--amplitude", "1.5", "--duration", "20",
        "--params", str(tmp_path / "truth.toml"), "--sensor-model", "--sensor-noise", "0.5",
        "--seed", "58", "--record", str(tmp_path / "seed58.rrd"), timeout=300,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    segments = read_logs([tmp_path / "seed58.rrd"])
    alone = fitting._fit(segments, None, None, 0, False, fitting.NODE_STEPS, 200, None)
    assert not alone.success  # the first start alone stalls, as it did in the study
    result = fitting.fit(segments)
    assert result.success and result.restarted
    assert result.sigma < 2.5e-3  # rad: the encoders' noise, not a misfit
    for name in ("km", "Dr", "Lp", "Lr"):
        lo, hi = result.interval(name)
        assert lo <= getattr(truth, name) <= hi, (name, lo, hi)
