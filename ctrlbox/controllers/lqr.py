"""LQR stabilizer about upright: the design (:func:`lqr_gain`) and the controller that wraps it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

import ctrlbox.values as values
from ctrlbox.controllers.base import (
    ControlContext,
    ControllerBase,
    ControllerError,
    as_batch,
    upright_error,
)


def lqr_gain(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, dt: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Linear-quadratic regulator for ``ẋ = A x + B u`` (or its zero-order-hold discretization).

    Parameters
    ----------
    A : (n, n) array
        Continuous-time state matrix (e.g. ``FurutaModel.linearize`` at upright).
    B : (n, m) array
        Continuous-time input matrix.
    Q : (n, n) array
        State weight, symmetric positive semi-definite.
    R : (m, m) array
        Input weight, symmetric positive definite.
    dt : float, optional
        Control period, s. Given, the plant is discretized with a zero-order hold at ``dt`` and
        the discrete Riccati equation solved (``dlqr``); None designs in continuous time.

    Returns
    -------
    K : (m, n) array
        Gain of the law ``u = -K x``.
    S : (n, n) array
        Solution of the Riccati equation: the cost-to-go is ``x' S x``.
    E : (n,) array
        Closed-loop poles: eigenvalues of ``A - B K`` (continuous, left half-plane when stable)
        or of ``Ad - Bd K`` (discrete, inside the unit circle when stable).

    Raises
    ------
    ControllerError
        If the weights are not finite or have the wrong shapes, or no stabilizing solution exists.

    Examples
    --------
    >>> from ctrlbox import FurutaModel
    >>> model = FurutaModel()
    >>> A, B = model.linearize(model.upright, 0.0)
    >>> K, S, E = lqr_gain(A, B, np.diag([5, 1, 0.1, 0.1]), np.eye(1), dt=0.004)
    >>> bool(np.all(np.abs(E) < 1))
    True
    """
    import control  # imports matplotlib: only pay for it when an LQR is designed

    A, B = np.atleast_2d(np.asarray(A, float)), np.asarray(B, float).reshape(len(A), -1)
    Q, R = np.atleast_2d(np.asarray(Q, float)), np.atleast_2d(np.asarray(R, float))
    n, m = B.shape
    if Q.shape != (n, n) or R.shape != (m, m):
        raise ControllerError(f"Q must be {n}x{n} and R {m}x{m}, got {Q.shape} and {R.shape}")
    if not (np.all(np.isfinite(Q)) and np.all(np.isfinite(R))):
        raise ControllerError("the LQR weights Q and R must be finite")
    try:
        if dt is None:
            K, S, E = control.lqr(A, B, Q, R)
        else:
            sysd = control.c2d(control.ss(A, B, np.eye(n), np.zeros((n, m))), dt, "zoh")
            K, S, E = control.dlqr(sysd.A, sysd.B, Q, R)
    except (ValueError, np.linalg.LinAlgError, control.ControlArgument) as exc:
        raise ControllerError(f"no LQR design for these weights: {exc}") from None
    return np.asarray(K, float), np.asarray(S, float), np.asarray(E).ravel()


@dataclass(frozen=True)
class LQROptions(values.Checked):
    """Options of :class:`LQRController`.

    Q : diagonal of the state weight (θ, α, θ̇, α̇), in 1/rad² and s²/rad², each >= 0.
    R : input weight, 1/V², > 0.
    discrete : design with ``dlqr`` on the model discretized (zero-order hold) at the control
        period; otherwise continuous-time ``lqr``.
    """

    Q: tuple[float, ...] = values.field((5.0, 1.0, 0.1, 0.1), 0.0, size=4)
    R: float = values.field(1.0, 0.0, low_open=True)
    discrete: bool = True


class LQRController(ControllerBase):
    """Linear-quadratic regulator about upright.

    Law
    ---
    ``u = −K (θ, α − π, θ̇, α̇)``, K from :func:`lqr_gain`: python-control's ``dlqr`` (default;
    the model's continuous linearization discretized with a zero-order hold at the control
    period) or ``lqr``. Valid near upright; use it as the stabilizer of a handover.

    Attributes
    ----------
    K : (4,) gain; S : (4, 4) Riccati solution; poles : (4,) closed-loop poles (discrete ones
    with ``discrete=true``).

    Options
    -------
    See :class:`LQROptions`: Q (diagonal), R, discrete.
    """

    name: ClassVar[str] = "lqr"
    Options: ClassVar[type] = LQROptions
    # It holds the pendulum near upright and cannot swing it up (`ctrlbox run` warns when it
    # starts a swing-up episode).
    stabilizer_only: ClassVar[bool] = True

    def __init__(self, ctx: ControlContext, **options: object) -> None:
        super().__init__(ctx, **options)
        opts: LQROptions = self.options
        A, B = ctx.model.linearize(ctx.model.upright, 0.0)
        K, self.S, self.poles = lqr_gain(
            A, B, np.diag(opts.Q), np.array([[opts.R]]), ctx.dt if opts.discrete else None
        )
        self.K = K.reshape(4)

    def __call__(self, x: np.ndarray, reward: np.ndarray | None = None) -> np.ndarray:
        return -(upright_error(as_batch(x)) @ self.K)
