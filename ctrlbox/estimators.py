"""State estimators: the full state (θ, α, θ̇, α̇) from encoder angles.

The rig measures only the two joint angles, quantized by the encoders (2π/2048 rad per count) and
possibly noisy, once per control period; a sample may also be missing (a dropped message). An
estimator turns that stream into the state estimate the controllers act on. The simulated target's
sensor model and the hardware target use the same estimators, so the filter is exercised in
simulation too.

Every estimator runs B independent episodes side by side and has the same two calls:

- ``reset(angles)``: start at rest at ``angles`` (B, 2) = (θ, α); returns the estimate (B, 4).
- ``update(angles, u=None)``: one control period ``dt`` later; ``angles`` (B, 2), or None when the
  sample is missing (the estimator predicts across the gap); ``u`` (B,) the voltage applied during
  the last period, for model-based estimators (the two here ignore it). Returns (B, 4).

Angles are continuous (unwrapped, multi-turn) as encoder counts are: a jump of 2π between two
samples is read as a real turn of the joint, so do not wrap them before passing them in.

Registry names: ``kalman`` (:class:`KalmanRateEstimator`, the default) and ``diff``
(:class:`DifferentiatorEstimator`); :func:`make_estimator` builds one by name.
"""

from __future__ import annotations

import math
from typing import Any, Protocol, runtime_checkable

import numpy as np

import ctrlbox.values as values

ENCODER_COUNTS = 2048  # counts per revolution of both encoders (FurutaParams.encoder_counts)
ENCODER_STEP = 2 * math.pi / ENCODER_COUNTS  # rad per count


def quantization_std(counts_per_rev: int) -> float:
    """Std of the rounding error of an encoder with ``counts_per_rev`` counts, rad (uniform
    over one count: step / sqrt(12))."""
    if not counts_per_rev >= 1:
        raise ValueError(f"counts_per_rev must be >= 1, got {counts_per_rev!r}")
    return 2 * math.pi / counts_per_rev / math.sqrt(12)


QUANTIZATION_STD = quantization_std(ENCODER_COUNTS)  # of the default encoders, rad

# Tuned on energy swing-ups of the default rig at 250 Hz with 2048-count encoders (see
# KalmanRateEstimator, "Tuning"): within 1 % of the lowest RMS rate error, at less voltage chatter
# under an LQR than the minimum (~225 rad/s²).
DEFAULT_ACCEL_STD = 200.0  # rad/s²


@runtime_checkable
class StateEstimator(Protocol):
    """What the targets need from an estimator (see the module docstring)."""

    dt: float
    batch_size: int

    def reset(self, angles: np.ndarray) -> np.ndarray: ...

    def update(self, angles: np.ndarray | None, u: np.ndarray | None = None) -> np.ndarray: ...


class _BatchEstimator:
    """Argument checks shared by the estimators: B episodes, angles (B, 2), voltages (B,)."""

    def __init__(self, dt: float, batch_size: int) -> None:
        values.check(dt, "dt", low=0.0, low_open=True, unit="s")
        values.check(batch_size, "batch_size", low=1)
        if int(batch_size) != batch_size:
            raise values.BadValueError(f"batch_size must be an integer, got {batch_size}")
        self.dt = float(dt)
        self.batch_size = int(batch_size)
        self._ready = False

    def _angles(self, angles: np.ndarray) -> np.ndarray:
        z = np.asarray(angles, dtype=float)
        if z.shape != (self.batch_size, 2):
            raise ValueError(
                f"angles must have shape ({self.batch_size}, 2) = (theta, alpha) per episode, "
                f"got {z.shape}"
            )
        if not np.isfinite(z).all():
            raise ValueError("angles must be finite; pass angles=None for a missing sample")
        return z

    def _check_update(self, u: np.ndarray | None) -> None:
        if not self._ready:
            raise RuntimeError("call reset(angles) before update()")
        if u is not None:
            u = np.asarray(u, dtype=float)
            if u.shape not in ((self.batch_size,), ()):
                raise ValueError(
                    f"u must be a scalar or have shape ({self.batch_size},), got {u.shape}"
                )


class KalmanRateEstimator(_BatchEstimator):
    """Kalman filter with a white-acceleration model of each joint (filterpy).

    Model
    -----
    State ``(θ, α, θ̇, α̇)``; each joint moves at constant rate over a period, driven by an
    acceleration that is constant within the period and white across periods, std ``accel_std``:
    ``F = [[I, dt I], [0, I]]``, ``Q = G Gᵀ accel_std²`` with ``G = (dt²/2, dt)`` per joint
    (``filterpy.common.Q_discrete_white_noise``). The measurement is the two angles with
    independent noise of std ``angle_std``: ``H = [I, 0]``, ``R = angle_std² I``.

    One ``filterpy.kalman.KalmanFilter`` serves the whole batch: its state ``x`` holds the B
    episodes as columns, (4, B). Its covariance and gain do not depend on the data, and a sample
    is missing for all episodes at once, so every episode has the same covariance; each column
    is filtered independently of the others.

    Fast path
    ---------
    The filter starts from its steady-state covariance (the solution of the discrete Riccati
    equation), so with a sample every period the gain is constant and each step is filterpy's
    ``predict_steadystate`` plus ``x += K (z − H x)``. A missing sample grows the covariance; the
    filter then runs filterpy's full ``predict``/``update`` until the gain is back at its steady
    value (within ``1e-9`` relative), and returns to the fast path. ``steady_state=False`` always
    runs the full recursion (same numbers to ~1e-9).

    Tuning
    ------
    ``accel_std`` sets the bandwidth: larger follows hard accelerations with less lag (the energy
    swing-up's bang-bang voltage drives the pendulum at up to ~700 rad/s², hundreds near upright
    during the catch), smaller averages out more quantization and makes a stabilizer chatter
    less. The default, 200 rad/s², comes from energy swing-ups (2 s from near hanging, six
    starts) of the default rig at 250 Hz with 2048-count encoders. RMS rate error (θ̇ / α̇, rad/s):

    ============  ===========  ===========  ===========  ===========  ===========
    accel_std     100          200          225 (min)    300          500
    ============  ===========  ===========  ===========  ===========  ===========
    Kalman        0.65 / 0.56  0.49 / 0.44  0.48 / 0.45  0.50 / 0.47  0.61 / 0.59
    ============  ===========  ===========  ===========  ===========  ===========

    Finite differences of the quantized angles: 0.55 / 0.50; the 50 rad/s differentiator: ~3.
    Under an LQR near upright lower is quieter: the command's quantization chatter is ~0.5 V RMS
    at 100, ~0.9 V at 200, ~1.1 V at 300. 200 is within 1 % of the best tracking with less
    chatter. With extra sensor noise, raise ``angle_std`` rather than lowering ``accel_std``.
    The steady-state posterior std of each rate is :attr:`rate_std` (0.50 rad/s by default).

    Parameters
    ----------
    dt : control period, s.
    batch_size : number B of independent episodes.
    accel_std : std of the white acceleration, rad/s² (per period, both joints).
    angle_std : std of the angle measurement, rad; the default is the quantization error of
        2048-count encoders, 2π/2048/√12. Add sensor noise in quadrature.
    steady_state : use the constant-gain fast path whenever the covariance is at steady state.
    """

    def __init__(
        self,
        dt: float,
        batch_size: int = 1,
        accel_std: float = DEFAULT_ACCEL_STD,
        angle_std: float = QUANTIZATION_STD,
        steady_state: bool = True,
    ) -> None:
        super().__init__(dt, batch_size)
        values.check(accel_std, "accel_std", low=0.0, low_open=True, unit="rad/s²")
        values.check(angle_std, "angle_std", low=0.0, low_open=True, unit="rad")
        # Importing filterpy takes ~0.85 s (mostly scipy): do it only where a filter is built.
        from filterpy.common import Q_discrete_white_noise
        from filterpy.kalman import KalmanFilter
        from scipy.linalg import solve_discrete_are

        self.accel_std = float(accel_std)
        self.angle_std = float(angle_std)
        self.steady_state = bool(steady_state)

        eye2, zero2 = np.eye(2), np.zeros((2, 2))
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.F = np.block([[eye2, self.dt * eye2], [zero2, eye2]])
        kf.H = np.hstack([eye2, zero2])
        # order_by_dim=False interleaves the joints: (θ, α, θ̇, α̇), our state order.
        kf.Q = Q_discrete_white_noise(
            dim=2, dt=self.dt, var=self.accel_std**2, block_size=2, order_by_dim=False
        )
        kf.R = self.angle_std**2 * eye2
        self._kf = kf

        # Steady state: the prior covariance solves the filter's Riccati equation.
        P_prior = solve_discrete_are(kf.F.T, kf.H.T, kf.Q, kf.R)
        S = kf.H @ P_prior @ kf.H.T + kf.R
        K = P_prior @ kf.H.T @ np.linalg.inv(S)
        I_KH = np.eye(4) - K @ kf.H
        self.steady_gain = K  # (4, 2)
        self.steady_covariance = I_KH @ P_prior @ I_KH.T + K @ kf.R @ K.T  # posterior, (4, 4)
        self._gain_tol = 1e-9 * np.abs(K).max()
        self._steady = False

    @property
    def rate_std(self) -> float:
        """Steady-state posterior std of each rate estimate (model-based), rad/s."""
        return float(math.sqrt(self.steady_covariance[2, 2]))

    def reset(self, angles: np.ndarray) -> np.ndarray:
        """Start at rest at ``angles`` (B, 2), at steady-state covariance; returns (B, 4)."""
        z = self._angles(angles)
        kf = self._kf
        kf.x = np.zeros((4, self.batch_size))  # (4, B): one column per episode
        kf.x[:2] = z.T
        kf.P = self.steady_covariance.copy()
        kf.K = self.steady_gain.copy()
        self._steady = self.steady_state
        self._ready = True
        return kf.x.T.copy()

    def update(self, angles: np.ndarray | None, u: np.ndarray | None = None) -> np.ndarray:
        """One period on: filter ``angles`` (B, 2), or predict when None; returns (B, 4)."""
        self._check_update(u)  # u is validated, but the white-acceleration model has no input
        kf = self._kf
        if angles is None:
            kf.predict()
            self._steady = False
            return kf.x.T.copy()
        z = self._angles(angles).T  # (2, B)
        if self._steady:
            kf.predict_steadystate()
            # filterpy's update_steadystate reshapes z to a single column; this is its formula.
            kf.x = kf.x + kf.K @ (z - kf.H @ kf.x)
        else:
            # With H given, filterpy's update skips its one-column reshape of z, so x and z may
            # hold B columns; the covariance algebra does not involve them.
            kf.predict()
            kf.update(z, H=kf.H)
            if self.steady_state and np.abs(kf.K - self.steady_gain).max() <= self._gain_tol:
                kf.P = self.steady_covariance.copy()
                kf.K = self.steady_gain.copy()
                self._steady = True
        return kf.x.T.copy()


class DifferentiatorEstimator(_BatchEstimator):
    """First-order filtered differentiator ``ωc s / (s + ωc)``, bilinear (Tustin) discretization.

    Law
    ---
    With ``k = 2/dt``: ``H(z) = b0 (1 − z⁻¹) / (1 + a1 z⁻¹)``, ``b0 = ωc k / (k + ωc)``,
    ``a1 = (ωc − k) / (k + ωc)``, i.e. ``rate[n] = −a1 rate[n−1] + b0 (angle[n] − angle[n−1])``
    per joint. The angles are passed through unchanged. A ramp's rate is reproduced exactly in
    steady state (unit gain at DC for the derivative); the filter's time constant is 1/ωc.

    On a missing sample the rate is held and the angle extrapolated, ``angle += rate · dt``; the
    extrapolated angle becomes the previous sample, so the next real sample corrects the drift
    without a spike. (Feeding the extrapolated angle through the recursion also leaves the rate
    unchanged: ``−a1 + b0 dt = 1``.)

    Parameters
    ----------
    dt : control period, s.
    batch_size : number B of independent episodes.
    cutoff : ωc, the filter's corner frequency, rad/s (50 rad/s ≈ 8 Hz by default).
    """

    def __init__(self, dt: float, batch_size: int = 1, cutoff: float = 50.0) -> None:
        super().__init__(dt, batch_size)
        values.check(cutoff, "cutoff", low=0.0, low_open=True, unit="rad/s")
        self.cutoff = float(cutoff)
        k = 2.0 / self.dt
        b0 = self.cutoff * k / (k + self.cutoff)
        a1 = (self.cutoff - k) / (k + self.cutoff)
        self.num = np.array([b0, -b0])  # coefficients of z⁰, z⁻¹
        self.den = np.array([1.0, a1])
        self._b0, self._a1 = b0, a1
        self._angles_prev = np.zeros((self.batch_size, 2))
        self._rates = np.zeros((self.batch_size, 2))

    def reset(self, angles: np.ndarray) -> np.ndarray:
        """Start at rest at ``angles`` (B, 2); returns (B, 4)."""
        self._angles_prev = self._angles(angles).copy()
        self._rates = np.zeros((self.batch_size, 2))
        self._ready = True
        return np.hstack([self._angles_prev, self._rates])

    def update(self, angles: np.ndarray | None, u: np.ndarray | None = None) -> np.ndarray:
        """One period on: differentiate ``angles`` (B, 2), or extrapolate when None; (B, 4)."""
        self._check_update(u)  # u is validated, but the differentiator has no input
        if angles is None:
            self._angles_prev = self._angles_prev + self.dt * self._rates
        else:
            z = self._angles(angles)
            self._rates = -self._a1 * self._rates + self._b0 * (z - self._angles_prev)
            self._angles_prev = z.copy()
        return np.hstack([self._angles_prev, self._rates])


ESTIMATORS: dict[str, type[_BatchEstimator]] = {
    "kalman": KalmanRateEstimator,
    "diff": DifferentiatorEstimator,
}


def make_estimator(name: str, dt: float, batch_size: int = 1, **options: Any) -> StateEstimator:
    """Build the estimator registered as ``name`` (``kalman`` or ``diff``) with its options.

    Raises
    ------
    ValueError : on an unknown name; the message lists the valid ones.
    """
    try:
        cls = ESTIMATORS[name]
    except KeyError:
        raise ValueError(
            f"unknown estimator {name!r}; valid estimators: {', '.join(ESTIMATORS)}"
        ) from None
    return cls(dt, batch_size=batch_size, **options)
