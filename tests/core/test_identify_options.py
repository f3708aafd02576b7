"""`identify --delay` and `--offsets` through the fit itself: a log whose motor acts two samples
late and whose pendulum encoder was zeroed 30 mrad off hanging, made here from the model with
encoder noise and quantization (the truth is known by construction)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ctrlbox.identify.fit import fit
from ctrlbox.identify.logs import Segment
from ctrlbox.model import FurutaModel, FurutaParams

DT = 0.004
DELAY = 2
OFFSET = 0.03  # rad
TRUTH = FurutaParams().replace(Lp=0.14, Dr=0.0010, Dp=2e-5, Cr=0.002, Cp=1e-4)
STEP = 2 * math.pi / 2048


@pytest.fixture(scope="module")
def log() -> Segment:
    rng = np.random.default_rng(3)
    n = 2000
    levels = rng.choice([-1.5, 1.5], size=n // 10 + 1)
    u = np.repeat(levels, 10)[:n]
    late = np.concatenate([np.zeros(DELAY), u])[:n]  # what the motor saw
    x = FurutaModel(TRUTH).rollout(np.zeros(4), late[None, : n - 1], DT)[0]
    counts = x[:, :2] / STEP + rng.normal(0.0, 0.5, size=(n, 2))
    angles = np.round(counts) * STEP
    return Segment(angles[:, 0], angles[:, 1] + OFFSET, u, DT, "late-and-offset")


@pytest.fixture(scope="module")
def fits(log):
    return (
        fit([log], delay=DELAY, offsets=True),
        fit([log], delay=0, offsets=True, max_iter=80),
    )


def test_with_the_delay_and_the_offset_estimated_the_rig_is_recovered(fits):
    right, _ = fits
    assert right.success
    for name, value, std in zip(right.names, right.estimate, right.std, strict=True):
        true = getattr(TRUTH, name)
        assert abs(value - true) < 4 * std, (name, value, true, std)
    (offset,), (offset_std,) = right.offsets, right.offset_std
    assert abs(offset - OFFSET) < 4 * offset_std and offset_std < 2e-3
    # residuals: the encoder's noise, 0.5 counts and quantization's 1/12 count²
    assert right.sigma == pytest.approx(STEP * math.sqrt(0.25 + 1 / 12), rel=0.1)


def test_without_the_delay_the_fit_is_worse_and_biased(fits):
    right, wrong = fits
    assert wrong.sigma > 1.3 * right.sigma
    km = wrong.names.index("km")
    # the late motor biases the motor's constant several times more than the right fit errs
    assert abs(wrong.estimate[km] - TRUTH.km) > 5 * abs(right.estimate[km] - TRUTH.km)


def test_the_residuals_whiteness_tells_a_right_model_from_a_wrong_one(fits):
    # The right fit leaves the encoders' white noise (lag-1 autocorrelation ~1/√N of 0); the
    # one without the motor's delay leaves a slow, correlated error, which identify flags
    # (its intervals, made for white noise, would be too narrow).
    from ctrlbox.identify.fit import CORRELATED
    from ctrlbox.identify.report import correlated, preset_text

    right, wrong = fits
    assert max(abs(v) for v in right.lag1) < 0.1, right.lag1
    assert max(wrong.lag1) > 2 * CORRELATED, wrong.lag1
    assert not correlated(right) and correlated(wrong)
    assert "not white noise" in preset_text(wrong, ["log"])
    assert "not white noise" not in preset_text(right, ["log"])
