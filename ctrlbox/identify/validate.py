"""How well a parameter set predicts a log it was not fitted on.

Three numbers per angle, for any model (the identified one and the nominal one side by side):

- **free-run fit %**: the model simulated through the whole log from a start state fitted to its
  first 0.2 s, driven by the logged voltage: ``100 (1 − ‖y − ŷ‖ / ‖y − mean y‖)`` (100 is
  perfect, 0 no better than the mean, negative worse). On upright (closed-loop) data an open-loop
  simulation of the unstable pendulum leaves any model within a second, so there the
  prediction errors below are the measure;
- **one-step** and **0.2 s prediction errors** (RMS, rad): every 0.2 s along the log, the state
  is fitted to the preceding 0.2 s of angles (the model's own estimate of where the rig is, as a
  moving-horizon estimator would make it), then predicted forward from there with the logged
  voltage and compared with the angles that followed: one sample ahead, and over the next
  0.2 s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ctrlbox.identify.fit import SUBSTEPS, interval_function, step_function
from ctrlbox.identify.logs import Segment
from ctrlbox.model import FurutaModel, FurutaParams

WINDOW_S = 0.2  # the state of each prediction is fitted to this much of the log before it
HORIZON_S = 0.2  # and predicted this far ahead


@dataclass(frozen=True)
class Score:
    """One model on one segment: each tuple is (θ, α)."""

    source: str
    upright: bool
    fit_percent: tuple[float, float]
    one_step: tuple[float, float]
    horizon: tuple[float, float]
    windows: int


def _fit_percent(y: np.ndarray, y_hat: np.ndarray) -> float:
    ok = np.isfinite(y)
    if not np.all(np.isfinite(y_hat[ok])):
        return -math.inf
    spread = np.linalg.norm(y[ok] - np.mean(y[ok]))
    return float(100.0 * (1.0 - np.linalg.norm(y[ok] - y_hat[ok]) / max(spread, 1e-12)))


def _start_guess(segment: Segment, at: int) -> np.ndarray:
    """Angles at sample ``at`` and rates from a local quadratic fit of the next 10 samples."""
    k = np.arange(at, min(at + 11, segment.samples))
    x = np.zeros(4)
    for j, y in enumerate((segment.theta, segment.alpha)):
        ok = np.isfinite(y[k])
        if ok.sum() >= 3:
            c = np.polyfit((k[ok] - at) * segment.dt, y[k][ok], 2)
            x[j], x[2 + j] = c[2], c[1]
        else:
            x[j] = np.nanmean(y[k]) if ok.any() else 0.0
    return x


def score(params: FurutaParams, segment: Segment, delay: int = 0) -> Score:
    """The three measures of the module's docstring for ``params`` on ``segment``."""
    from scipy.optimize import least_squares

    dt, N = segment.dt, segment.samples
    u = segment.delayed_voltage(delay)
    y = np.column_stack([segment.theta, segment.alpha])
    W = max(2, round(WINDOW_S / dt))
    H = max(1, round(HORIZON_S / dt))
    step = step_function(params, dt)
    length = W + H
    window = interval_function(step, length + 1)
    x0 = ca.SX.sym("x0", 4)
    us = ca.SX.sym("u", length + 1)
    angles, x_end = window(x0, us)
    traj = ca.horzcat(x0[0:2], angles, x_end[0:2])  # samples 0..length+1
    simulate = ca.Function("window", [x0, us], [traj, ca.jacobian(ca.vec(traj), x0)])

    def estimate(start: int, n_fit: int) -> np.ndarray:
        """The state at ``start`` fitted to samples start..start+n_fit−1."""
        u_win = np.zeros(length + 1)
        avail = u[start : start + length + 1]
        u_win[: len(avail)] = avail
        target = y[start : start + n_fit]
        ok = np.isfinite(target.T.reshape(-1, order="F"))

        def residual(x: np.ndarray) -> np.ndarray:
            t, _ = simulate(x, u_win)
            e = np.asarray(t)[:, :n_fit].reshape(-1, order="F") - np.nan_to_num(
                target.T.reshape(-1, order="F")
            )
            return e[ok]

        def jacobian(x: np.ndarray) -> np.ndarray:
            _, jac = simulate(x, u_win)
            return np.asarray(jac)[: 2 * n_fit][ok]

        found = least_squares(residual, _start_guess(segment, start), jac=jacobian, method="lm")
        return found.x

    # Free run: the start state from the first window, then the whole log open loop.
    x_start = estimate(0, min(W + 1, N))
    model = FurutaModel(params, substeps=SUBSTEPS)  # the fit's integrator
    with np.errstate(all="ignore"):
        run = model.rollout(x_start, u[None, : N - 1], dt)[0]
    fit_pct = tuple(_fit_percent(y[:, j], run[:, j]) for j in range(2))

    # Predictions: state fitted to [s, s+W], predicted over s+W+1 .. s+W+H.
    one, ahead, count = [], [], 0
    for s in range(0, N - length - 1, H):
        x_s = estimate(s, W + 1)
        u_win = u[s : s + length + 1]
        t, _ = simulate(x_s, u_win)
        pred = np.asarray(t).T[W + 1 : W + 1 + H]
        truth = y[s + W + 1 : s + W + 1 + H]
        one.append(pred[0] - truth[0])
        ahead.append(pred - truth)
        count += 1
    if count:
        one_arr = np.array(one)
        ahead_arr = np.concatenate(ahead)
        one_step = tuple(float(np.sqrt(np.nanmean(one_arr[:, j] ** 2))) for j in range(2))
        horizon = tuple(float(np.sqrt(np.nanmean(ahead_arr[:, j] ** 2))) for j in range(2))
    else:
        one_step = horizon = (math.nan, math.nan)
    return Score(segment.source, segment.upright, fit_pct, one_step, horizon, count)
