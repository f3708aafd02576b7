"""Grey-box estimation of the plant's parameters from encoder angles, with its uncertainty.

The model is the project's own (:func:`ctrlbox.model.furuta.furuta_xdot`), with some fields of
:class:`~ctrlbox.model.FurutaParams` as unknowns. Only the angles are measured, so the problem is
an output-error one, solved by **multiple shooting**: every ``node_steps`` samples the state is an
unknown too, the model integrates (RK4) from each node to the next, continuity is a constraint,
and the squared angle errors of every sample are minimized: by ipopt with a Gauss-Newton Hessian
(``JᵀJ``), for half the iteration budget at most, then by :func:`_gauss_newton` from where ipopt
stopped (it confirms a converged fit in a step or two, and finishes one where ipopt cycled, as
it does on a misspecified model: measured on a wrong ``--fix``; from the first guess alone it
can stall on a bound). A first start that stalls is restarted once from a fit of the log's
first quarter (:func:`fit`). Unlike simulating the whole log
from its start, this stays well posed on unstable (upright) data and on long logs.

What the data can identify
--------------------------
The equations of motion ``M(α) q̈ = F`` involve the parameters only through ten lumped terms
(the inertias c0 and c3, the coupling c1 and c2, the gravity term c4, the voltage-to-torque gain
km/Rm, the arm's damping with the back-EMF km²/Rm + Dr, and Dp, Cr, Cp), and multiplying all ten
by one factor changes no trajectory. So one scale must be fixed: the pendulum's mass ``Mp`` (a
kitchen scale weighs it), with gravity ``g`` and the motor's resistance ``Rm`` (an ohmmeter),
which separates the back-EMF from the arm's viscous damping. The other nine, :data:`ESTIMATED`,
map one to one to the lumped terms: the lengths from ratios (Lp = 2 g c1 / c4, Lr = g c2 / c4),
the inertias from c0 and c3, km from the gain. ``fix`` holds any of them at a measured value.

Uncertainty
-----------
At the optimum, with ``J`` the residuals' Jacobian and ``G`` the constraints', the unknowns'
covariance is ``σ² [[JᵀJ, Gᵀ], [G, 0]]⁻¹`` (its upper-left block; the Gauss-Newton
approximation of a constrained least-squares problem), ``σ²`` the residuals' variance; the
95 % intervals are ±1.96 standard deviations. The Fisher information of the parameters in
relative units (each divided by its estimate, or by a floor for a friction near 0) gives the
condition number and the least-excited direction. The intervals assume white measurement
noise; the residuals' lag-1 autocorrelation (``Fit.lag1``) says whether they are: on the
simulated encoders (noise and quantization) it is within ±0.03, and 93 % of the intervals
cover the truth (``make identify-coverage``, 59 fits: about 10 % too narrow along the
least-excited direction); above :data:`CORRELATED` (a model error, a delay not given)
``identify`` warns that they are too narrow.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import casadi as ca
import numpy as np

from ctrlbox.identify.logs import Segment
from ctrlbox.model.furuta import furuta_xdot, rk4
from ctrlbox.model.params import FurutaParams

# The parameters a fit estimates unless fixed, and the ones it always holds (the scale).
ESTIMATED = ("Lp", "Lr", "Jr", "Jp", "km", "Dr", "Dp", "Cr", "Cp")
HELD = ("g", "Rm", "Mp")
UNITS = {
    "Lp": "m",
    "Lr": "m",
    "Jr": "kg·m²",
    "Jp": "kg·m²",
    "km": "V·s/rad",
    "Dr": "N·m·s/rad",
    "Dp": "N·m·s/rad",
    "Cr": "N·m",
    "Cp": "N·m",
    "g": "m/s²",
    "Rm": "Ω",
    "Mp": "kg",
}
# Unknowns are solved for in units of max(|base value|, floor): the frictions may be near 0.
SCALE_FLOOR = {"Dr": 1e-4, "Dp": 1e-5, "Cr": 1e-3, "Cp": 1e-4}
NODE_STEPS = 20  # samples between shooting nodes (0.08 s at 250 Hz)
SUBSTEPS = 4  # RK4 substeps per sample period: the project's simulation (FurutaModel), which
# a rig's Coulomb friction needs (its smooth law is stiff near rest: 2 substeps diverge)
Z95 = 1.959963984540054  # the normal distribution's two-sided 95 % quantile
# Above this lag-1 autocorrelation the residuals are not white noise (a model error, a delay
# not given, slow drift): the intervals, which assume white noise, are then too narrow. White
# residuals of N samples scatter by 1/√N (0.014 for 5,000); measured: 0.01-0.03 on the noisy
# simulated excitations, 0.97 on a log with a two-sample motor delay fitted without --delay.
CORRELATED = 0.2
# A start that stalls is restarted from a fit of each segment's first part: this share of it,
# and at least this many samples (1 s at 250 Hz).
RESTART_SHARE = 0.25
RESTART_MIN = 250


@dataclass
class Fit:
    """The outcome of :func:`fit`.

    params : the identified parameter set (estimates in, the rest as given).
    names, estimate, std : the estimated fields, their values and standard deviations.
    correlation : their correlation matrix.
    fisher_condition : the condition number of their Fisher information, relative units.
    weakest : the least-excited direction (unit vector over ``names``, relative units).
    sigma : the angle residuals' standard deviation, rad.
    rms : per segment, the (θ, α) residuals' RMS, rad.
    lag1 : the (θ, α) residuals' lag-1 autocorrelation, pooled over the segments: near 0 when
        they are the encoders' white noise, as the intervals assume (:data:`CORRELATED`).
    fitted : per segment, the fitted trajectory's angles (N, 2).
    offsets : per segment, the estimated α offset (rad), or None when not estimated.
    at_bound : the estimated fields that ended on a bound (a friction at 0).
    success, iterations, seconds : the solvers' outcome (over every start).
    restarted : the first start stalled and the fit was restarted from a fit of the log's first
        part (:func:`fit`).
    """

    params: FurutaParams
    names: tuple[str, ...]
    estimate: np.ndarray
    std: np.ndarray
    correlation: np.ndarray
    fisher_condition: float
    weakest: np.ndarray
    sigma: float
    rms: list[tuple[float, float]]
    lag1: tuple[float, float]
    fitted: list[np.ndarray]
    segments: list[Segment]
    fixed: dict[str, float]
    delay: int = 0
    offsets: list[float] | None = None
    offset_std: list[float] | None = None
    at_bound: list[str] = field(default_factory=list)
    success: bool = True
    iterations: int = 0
    seconds: float = 0.0
    restarted: bool = False

    @property
    def half_width(self) -> np.ndarray:
        """The 95 % intervals' half-widths."""
        return Z95 * self.std

    def interval(self, name: str) -> tuple[float, float]:
        """The 95 % interval of an estimated field (its lower end not below 0)."""
        i = self.names.index(name)
        lo, hi = self.estimate[i] - self.half_width[i], self.estimate[i] + self.half_width[i]
        return max(lo, 0.0), hi


def parse_fix(items: Sequence[str] | None) -> dict[str, float]:
    """``["Lp=0.129", ...]`` → ``{"Lp": 0.129}``; unknown names, non-numbers and non-finite
    values refused with the valid names."""
    names = [f.name for f in dataclasses.fields(FurutaParams)]
    fixed: dict[str, float] = {}
    for item in items or []:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep:
            raise ValueError(f"--fix {item!r}: expected NAME=VALUE, e.g. --fix Lp=0.129")
        if key not in names:
            raise ValueError(f"--fix {key!r}: unknown parameter; valid: {', '.join(names)}")
        try:
            value = float(text)
        except ValueError:
            raise ValueError(f"--fix {key}: {text!r} is not a number") from None
        if not math.isfinite(value):
            raise ValueError(f"--fix {key}: {text!r} is not a finite number")
        fixed[key] = value
    return fixed


def _symbolic_params(base: FurutaParams, free: Sequence[str], values: ca.SX) -> SimpleNamespace:
    fields = {f.name: getattr(base, f.name) for f in dataclasses.fields(base)}
    for i, name in enumerate(free):
        fields[name] = values[i]
    return SimpleNamespace(**fields)


def step_function(
    params: FurutaParams | SimpleNamespace, dt: float, substeps: int | None = None, z: Any = None
) -> ca.Function:
    """``(x, u[, z]) → x⁺``: one sample period of RK4 (``substeps``) at constant voltage."""
    x, u = ca.SX.sym("x", 4), ca.SX.sym("u")
    extra = [] if z is None else [z]
    f = ca.Function("xdot", [x, u, *extra], [furuta_xdot(params, x, u)])
    xn = rk4(lambda xk, uk: f(xk, uk, *extra), x, u, dt, substeps or SUBSTEPS)
    return ca.Function("step", [x, u, *extra], [xn])


def interval_function(step: ca.Function, length: int) -> ca.Function:
    """``(x0, u (length,), *rest) → (angles (2, length), x_end)``: the angles at samples
    1..length−1 of an interval, then its end state, from ``step`` applied ``length`` times."""
    n_extra = step.n_in() - 2
    x0 = ca.SX.sym("x0", 4)
    us = ca.SX.sym("u", length)
    rest = [ca.SX.sym(f"p{i}", step.size1_in(2 + i)) for i in range(n_extra)]
    x = x0
    angles = []
    for k in range(length):
        x = step(x, us[k], *rest)
        if k < length - 1:
            angles.append(x[0:2])
    out = ca.horzcat(*angles) if angles else ca.SX(2, 0)
    return ca.Function("interval", [x0, us, *rest], [out, x])


@dataclass
class _Layout:
    """Where each segment's nodes, samples and inputs sit in the stacked problem."""

    starts: list[int]  # first interval of each segment
    counts: list[int]  # intervals of each segment
    y_node: np.ndarray  # (2, M) measured angles at the nodes
    y_inner: np.ndarray  # (2, (K−1)·M) measured angles inside the intervals
    y_end: np.ndarray  # (2, S) measured angles at each segment's last interval's end
    u: np.ndarray  # (K, M) inputs of each interval
    x0: np.ndarray  # (4, M) first guess of the nodes
    segment_of: np.ndarray  # (M,) segment of each interval


def _layout(segments: Sequence[Segment], K: int, delay: int) -> _Layout:
    from scipy.signal import savgol_filter

    starts, counts, nodes, inner, ends, us, guesses, owner = [], [], [], [], [], [], [], []
    total = 0
    for s_index, s in enumerate(segments):
        N = s.samples
        M = max(1, math.ceil((N - 1) / K))
        length = 1 + M * K
        y = np.full((2, length), np.nan)
        y[0, :N], y[1, :N] = s.theta, s.alpha
        u = np.zeros(length)
        u[:N] = s.delayed_voltage(delay)
        # First guess: angles as measured (gaps filled), rates from a Savitzky-Golay derivative.
        filled = np.empty((2, N))
        k = np.arange(N)
        for j in range(2):
            ok = np.isfinite(y[j, :N])
            filled[j] = np.interp(k, k[ok], y[j, :N][ok])
        window = min(21, N - (1 - N % 2))
        rates = savgol_filter(filled, window, 3, deriv=1, delta=s.dt, axis=1)
        at = np.arange(M) * K
        guesses.append(np.vstack([filled[:, at], rates[:, at]]))
        nodes.append(y[:, at])
        inner.append(np.stack([y[:, a + 1 : a + K] for a in at], axis=1).reshape(2, -1))
        ends.append(y[:, M * K : M * K + 1])
        us.append(np.stack([u[a : a + K] for a in at], axis=1))
        starts.append(total)
        counts.append(M)
        owner.append(np.full(M, s_index))
        total += M
    return _Layout(
        starts=starts,
        counts=counts,
        y_node=np.hstack(nodes),
        y_inner=np.hstack(inner),
        y_end=np.hstack(ends),
        u=np.hstack(us),
        x0=np.hstack(guesses),
        segment_of=np.concatenate(owner),
    )


def fit(
    segments: Sequence[Segment],
    base: FurutaParams | None = None,
    fix: dict[str, float] | None = None,
    delay: int = 0,
    offsets: bool = False,
    node_steps: int = NODE_STEPS,
    max_iter: int = 200,
    on_iteration: Callable[[int, float], None] | None = None,
) -> Fit:
    """Fit the model to ``segments`` (see the module's docstring).

    A first start that stalls short of its budget (both solvers stopped where they could not
    improve) is restarted once, within the budget left: the first :data:`RESTART_SHARE` of each
    segment is fitted from ``base``, then the whole log from that fit (``Fit.restarted``).
    Measured: one of 60 noisy excitations of the coverage study stalled from the ``paper``
    preset at a cost 4,500 times the converged one, at any budget; its first quarter fitted
    from the same preset converged, and the whole log from there.

    Parameters
    ----------
    base : the first guess and the source of every field not estimated (default: ``paper``).
    fix : fields held at a value (``{"Lp": 0.129}``): taken out of the estimation if estimated,
        the value used if held (``Mp``, the scale).
    delay : input delay, samples: the motor sees each voltage ``delay`` periods late.
    offsets : also estimate a constant offset of each segment's α (an encoder zeroed away from
        hanging at rest).
    on_iteration : called with (iteration, objective) as ipopt goes (a progress bar).

    Raises
    ------
    ValueError : a fixed value out of its field's range, or nothing left to estimate.
    """
    started = time.perf_counter()
    options = dict(fix=fix, delay=delay, offsets=offsets, node_steps=node_steps)
    first = _fit(segments, base, max_iter=max_iter, on_iteration=on_iteration, **options)
    left = int(max_iter) - first.iterations
    if first.success or left < 2:
        return first
    heads = [_head(s, max(RESTART_MIN, math.ceil(RESTART_SHARE * s.samples))) for s in segments]
    if all(h.samples == s.samples for h, s in zip(heads, segments, strict=True)):
        return first  # too short to cut: the first part would be the whole log

    def counted(done: int) -> Callable[[int, float], None] | None:  # the bar goes on counting
        return None if on_iteration is None else (lambda i, cost: on_iteration(done + i, cost))

    try:
        head = _fit(
            heads, base, max_iter=left // 2, on_iteration=counted(first.iterations), **options
        )
    except ValueError:
        return first
    used = first.iterations + head.iterations
    if not head.success or int(max_iter) - used < 1:
        return dataclasses.replace(first, iterations=used, seconds=time.perf_counter() - started)
    again = _fit(
        segments, head.params, max_iter=int(max_iter) - used, on_iteration=counted(used), **options
    )
    return dataclasses.replace(
        again,
        iterations=used + again.iterations,
        seconds=time.perf_counter() - started,
        restarted=True,
    )


def _head(segment: Segment, samples: int) -> Segment:
    """The first ``samples`` samples of ``segment`` (all of it when shorter)."""
    n = min(samples, segment.samples)
    return dataclasses.replace(
        segment, theta=segment.theta[:n], alpha=segment.alpha[:n], voltage=segment.voltage[:n]
    )


def _fit(
    segments: Sequence[Segment],
    base: FurutaParams | None,
    fix: dict[str, float] | None,
    delay: int,
    offsets: bool,
    node_steps: int,
    max_iter: int,
    on_iteration: Callable[[int, float], None] | None,
) -> Fit:
    """One start of :func:`fit` from ``base`` (its parameters are :func:`fit`'s)."""
    started = time.perf_counter()
    base = base or FurutaParams()
    fix = dict(fix or {})
    try:
        base = base.replace(**fix)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"--fix: {exc}") from None
    free = [name for name in ESTIMATED if name not in fix]
    if not free:
        raise ValueError(f"--fix holds every estimated parameter ({', '.join(ESTIMATED)})")
    if not segments:
        raise ValueError("no data to fit")
    if delay < 0:
        raise ValueError(f"--delay must be >= 0 samples, got {delay}")
    dt = segments[0].dt
    K = int(node_steps)
    P = len(free)
    scale = np.array([max(abs(getattr(base, n)), SCALE_FLOOR.get(n, 0.0)) for n in free])
    z = ca.SX.sym("z", P)
    sym = _symbolic_params(base, free, ca.vertcat(*[scale[i] * z[i] for i in range(P)]))
    step = step_function(sym, dt, z=z)
    interval = interval_function(step, K)

    lay = _layout(segments, K, delay)
    M = lay.x0.shape[1]
    S = len(segments)
    n_off = S if offsets else 0
    # The residuals in units of a nominal noise (a 2048-count encoder's quantization) so that the
    # objective is of the order of the number of samples.
    unit = 2 * math.pi / 2048 / math.sqrt(12)

    Z = ca.MX.sym("Z", P)
    D = ca.MX.sym("D", n_off)
    X = ca.MX.sym("X", 4, M)
    pred, x_end = interval.map(M, "thread", 2)(X, lay.u, Z)
    offset_row = ca.MX.zeros(1, M) if not offsets else ca.reshape(D[lay.segment_of.tolist()], 1, M)
    inner_offset = ca.reshape(ca.repmat(offset_row, K - 1, 1), 1, (K - 1) * M)

    def stack(y: np.ndarray, model: ca.MX, off: ca.MX) -> None:
        """Append the errors of the measured samples of ``y`` (2, n) against ``model``."""
        ok = np.isfinite(y)
        model_y = ca.vertcat(model[0, :], model[1, :] + off)
        residual_parts.append(ca.vec((ca.DM(np.where(ok, y, 0.0)) - model_y) / unit))
        masks.append(ok.reshape(-1, order="F"))  # ca.vec is column-major

    residual_parts: list[ca.MX] = []
    masks: list[np.ndarray] = []
    stack(lay.y_node, X[0:2, :], offset_row)
    stack(lay.y_inner, pred, inner_offset)
    last = [lay.starts[s] + lay.counts[s] - 1 for s in range(S)]
    stack(lay.y_end, x_end[0:2, last], ca.MX.zeros(1, S) if not offsets else D.T)
    mask = np.concatenate(masks)
    keep = np.flatnonzero(mask)
    r = ca.vertcat(*residual_parts)[keep.tolist()]

    links = [j for s in range(S) for j in range(lay.starts[s], lay.starts[s] + lay.counts[s] - 1)]
    g = ca.vec(X[:, [j + 1 for j in links]] - x_end[:, links]) if links else ca.MX(0, 1)
    w = ca.vertcat(Z, D, ca.vec(X))

    lower = np.full(P, 1e-3)
    upper = np.full(P, 1e3)
    for i, name in enumerate(free):
        if name in SCALE_FLOOR:
            lower[i] = 0.0
        if name in ("Cr", "Cp"):
            upper[i] = 1.0 / scale[i]
    z0 = np.array([getattr(base, n) for n in free]) / scale
    z0 = np.clip(z0, lower, upper)
    w0 = np.concatenate([z0, np.zeros(n_off), lay.x0.reshape(-1, order="F")])
    lbw = np.concatenate([lower, np.full(n_off, -math.pi), np.full(4 * M, -np.inf)])
    ubw = np.concatenate([upper, np.full(n_off, math.pi), np.full(4 * M, np.inf)])

    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    J_r = ca.jacobian(r, w)  # the solvers' and the covariance's
    residuals = ca.Function("residuals", [w], [r, g])
    jacobians = ca.Function("jacobians", [w], [J_r, ca.jacobian(g, w)])

    def sparse(m: ca.DM) -> sp.csc_matrix:
        m = ca.DM(m)
        rows, cols = m.sparsity().get_triplet()
        return sp.csc_matrix((np.asarray(m.nonzeros()), (rows, cols)), shape=m.shape)

    def values(point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r_v, g_v = residuals(point)
        return np.asarray(r_v).reshape(-1), np.asarray(g_v).reshape(-1)

    def slopes(point: np.ndarray) -> tuple[sp.csc_matrix, sp.csc_matrix]:
        J_v, G_v = jacobians(point)
        return sparse(J_v), sparse(G_v)

    calls = {"n": 0}

    class _Progress(ca.Callback):  # ipopt's iteration callback: a progress bar's ticks
        def __init__(self) -> None:
            ca.Callback.__init__(self)
            self.construct("progress", {})

        def get_n_in(self) -> int:
            return ca.nlpsol_n_out()

        def get_n_out(self) -> int:
            return 1

        def get_name_in(self, i: int) -> str:
            return ca.nlpsol_out(i)

        def get_name_out(self, i: int) -> str:
            return "ret"

        def get_sparsity_in(self, i: int) -> Any:
            n = ca.nlpsol_out(i)
            if n in ("f",):
                return ca.Sparsity.scalar()
            if n in ("x", "lam_x"):
                return ca.Sparsity.dense(w.shape[0])
            if n in ("g", "lam_g"):
                return ca.Sparsity.dense(g.shape[0])
            return ca.Sparsity(0, 0)

        def eval(self, arg: list) -> list:
            calls["n"] += 1
            if on_iteration is not None:
                on_iteration(calls["n"], float(arg[ca.nlpsol_out().index("f")]))
            return [0]

    options: dict[str, Any] = {
        "print_time": False,
        "ipopt": {
            "print_level": 0,
            "max_iter": max(int(max_iter) // 2, 1),  # the rest is Gauss-Newton's
            "acceptable_tol": 1e-4,
            "acceptable_obj_change_tol": 1e-8,
            "acceptable_iter": 5,
            "tol": 1e-9,
            "sb": "yes",
            "mu_strategy": "adaptive",
        },
    }
    # A Gauss-Newton Hessian (JᵀJ, no second derivatives): the least-squares structure, which
    # converges in a few iterations where ipopt's exact Hessian of the RK4 chain takes hundreds.
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", g.shape[0])
    gauss_newton = ca.Function(
        "gauss_newton",
        [w, ca.MX.sym("p", 0), lam_f, lam_g],
        [ca.triu(lam_f * ca.mtimes(J_r.T, J_r))],
        ["x", "p", "lam_f", "lam_g"],
        ["triu_hess_gamma_x_x"],
    )
    options["hess_lag"] = gauss_newton
    progress = _Progress() if on_iteration is not None else None
    if progress is not None:
        options["iteration_callback"] = progress
    solver = ca.nlpsol("identify", "ipopt", {"x": w, "f": 0.5 * ca.sumsqr(r), "g": g}, options)
    solution = solver(x0=w0, lbx=lbw, ubx=ubw, lbg=0.0, ubg=0.0)
    stats = solver.stats()
    # ipopt's bounds are relaxed by ~1e-8: a friction at 0 may come back as -1e-11
    w_ipopt = np.clip(np.asarray(solution["x"]).reshape(-1), lbw, ubw)
    used = int(stats.get("iter_count", 0))
    # Then Gauss-Newton from there: converged, it confirms in a step or two; where ipopt cycled
    # (a misspecified model, a wrong --fix) it finishes the job.
    w_hat, polish, success = _gauss_newton(
        values,
        slopes,
        w_ipopt,
        lbw,
        ubw,
        P,
        max_iter=max(int(max_iter) - used, 10),
        on_iteration=None
        if on_iteration is None
        else (lambda i, cost: on_iteration(used + i, cost)),
    )
    iterations = used + polish
    r_hat, _ = values(w_hat)
    Js, Gs = slopes(w_hat)

    # -- uncertainty: the Gauss-Newton covariance of the constrained least-squares problem
    n_w, n_g = Js.shape[1], Gs.shape[0]
    kkt = sp.bmat([[Js.T @ Js, Gs.T], [Gs, None]], format="csc")
    n_theta = P + n_off
    rhs = np.zeros((n_w + n_g, n_theta))
    rhs[np.arange(n_theta), np.arange(n_theta)] = 1.0
    try:
        block = spla.splu(kkt).solve(rhs)[:n_theta]
    except RuntimeError:  # singular: a direction the data do not see at all
        block = np.full((n_theta, n_theta), np.inf)
    dof = max(len(r_hat) - (n_w - n_g), 1)
    s2 = float(r_hat @ r_hat) / dof  # in units of `unit`²
    cov_z = s2 * block[:P, :P]
    cov = cov_z * np.outer(scale, scale)
    estimate = w_hat[:P] * scale
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        correlation = cov / np.outer(std, std)
    # Fisher information in relative units (per unit of each estimate, floors for frictions).
    rel = np.array(
        [max(abs(e), SCALE_FLOOR.get(n, 0.0)) for n, e in zip(free, estimate, strict=True)]
    )
    try:
        fisher = np.linalg.inv(cov / np.outer(rel, rel)) * s2 * unit**2
        eig, vec = np.linalg.eigh(0.5 * (fisher + fisher.T))
        condition = float(eig[-1] / eig[0]) if eig[0] > 0 else math.inf
        weakest = vec[:, 0] * np.sign(vec[np.argmax(np.abs(vec[:, 0])), 0])
    except np.linalg.LinAlgError:
        condition, weakest = math.inf, np.full(P, np.nan)

    # -- the fitted trajectories and each segment's residuals
    X_hat = w_hat[P + n_off :].reshape(4, M, order="F")
    pred_hat, end_hat = interval.map(M)(X_hat, lay.u, w_hat[:P])
    pred_hat, end_hat = np.asarray(pred_hat), np.asarray(end_hat)
    off_hat = w_hat[P : P + n_off] if offsets else np.zeros(S)
    fitted, rms, lagged = [], [], [[0.0, 0.0], [0.0, 0.0]]
    for s_index, s in enumerate(segments):
        cols = range(lay.starts[s_index], lay.starts[s_index] + lay.counts[s_index])
        pieces = []
        for j in cols:
            pieces.append(X_hat[0:2, j : j + 1])
            pieces.append(pred_hat[:, j * (K - 1) : (j + 1) * (K - 1)])
        pieces.append(end_hat[0:2, cols[-1] : cols[-1] + 1])
        traj = np.hstack(pieces)[:, : s.samples].T.copy()
        traj[:, 1] += off_hat[s_index]
        fitted.append(traj)
        measured = np.column_stack([s.theta, s.alpha])
        e = measured - traj
        rms.append(tuple(float(np.sqrt(np.nanmean(e[:, j] ** 2))) for j in range(2)))
        for j in range(2):  # Σ e_k e_{k+1}, Σ e_k², over pairs of measured samples
            d = e[:, j] - np.nanmean(e[:, j])
            pair = np.isfinite(d[1:]) & np.isfinite(d[:-1])
            lagged[j][0] += float(np.sum(d[1:][pair] * d[:-1][pair]))
            lagged[j][1] += float(np.nansum(d**2))
    lag1 = tuple(a / b if b > 0 else 0.0 for a, b in lagged)

    identified = base.replace(**{n: float(v) for n, v in zip(free, estimate, strict=True)})
    bound = [n for i, n in enumerate(free) if not lower[i] + 1e-6 < w_hat[i] < upper[i] - 1e-6]
    off_cov = s2 * np.diag(block[P:, P:]) if offsets else None
    return Fit(
        params=identified,
        names=tuple(free),
        estimate=estimate,
        std=std,
        correlation=correlation,
        fisher_condition=condition,
        weakest=weakest,
        sigma=math.sqrt(s2) * unit,
        rms=rms,
        lag1=lag1,
        fitted=fitted,
        segments=list(segments),
        fixed={n: float(getattr(base, n)) for n in HELD} | dict(fix),
        delay=int(delay),
        offsets=[float(v) for v in off_hat] if offsets else None,
        offset_std=[float(math.sqrt(max(v, 0.0))) for v in off_cov]  # rad: D is not scaled
        if off_cov is not None
        else None,
        at_bound=bound,
        success=success,
        iterations=iterations,
        seconds=time.perf_counter() - started,
    )


def _gauss_newton(
    values: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    slopes: Callable[[np.ndarray], tuple[Any, Any]],
    w0: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    n_params: int,
    max_iter: int = 200,
    on_iteration: Callable[[int, float], None] | None = None,
) -> tuple[np.ndarray, int, bool]:
    """min ½‖r(w)‖² s.t. g(w) = 0, lower ≤ w ≤ upper, by the constrained (generalized)
    Gauss-Newton method of multiple shooting, with Levenberg-Marquardt damping.

    Each step solves the linearized problem, ``[[JᵀJ + μ diag(JᵀJ), Gᵀ], [G, 0]] [Δ; λ] =
    [−Jᵀr; −g]``, with SuperLU (scipy.sparse); it is taken when it lowers the merit
    ``½‖r‖² + ρ‖g‖₁`` (ρ above the multipliers), else μ grows and the step is solved again.
    A variable at a bound whose step points out of the box is held there. Converged when the
    cost changes by less than 1e-9 of itself (or the parameters by less than 1e-9 of their
    scales on a full step) and the constraints hold to 1e-8.

    It runs from ipopt's point (:func:`fit`): ipopt with this Gauss-Newton Hessian converges on
    consistent data but cycles without end on a misspecified model (a wrong ``--fix``), which
    this method finishes; from a far first guess it can end on a bound (measured: the arm's
    inertia at its floor), which ipopt's interior point avoids.
    """
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    w = np.clip(w0, lower, upper)
    r, g = values(w)
    J, G = slopes(w)
    cost = 0.5 * float(r @ r)
    mu = 1e-8
    n = len(w)
    for iteration in range(1, max_iter + 1):
        H = (J.T @ J).tocsc()
        grad = J.T @ r
        diag = np.maximum(H.diagonal(), 1e-12 * max(float(H.diagonal().max()), 1.0))
        held = ((w <= lower) & (grad > 0)) | ((w >= upper) & (grad < 0))
        step = None
        for _ in range(4):  # a variable at a bound whose step points outward is held, re-solved
            damp = mu * diag + np.where(held, 1e12 * diag, 0.0)
            kkt = sp.bmat([[H + sp.diags(damp), G.T], [G, None]], format="csc")
            try:
                step = spla.splu(kkt).solve(np.concatenate([-grad, -g]))
            except RuntimeError:  # singular
                step = None
                break
            out = ~held & (((w <= lower) & (step[:n] < 0)) | ((w >= upper) & (step[:n] > 0)))
            if not out.any():
                break
            held |= out
        if step is None:  # damp harder and try again
            mu = mu * 100.0
            continue
        dw, lam = step[:n], step[n:]
        dw[held] = 0.0
        # The penalty follows this step's multipliers (a running maximum kept the large ones
        # of the first, far-off iterates and rejected full steps near the optimum: Maratos).
        rho = 2.0 * float(np.max(np.abs(lam), initial=0.0))
        merit = cost + rho * float(np.abs(g).sum())
        # Backtracking on the exact-penalty merit: the step is a descent direction for it.
        alpha, accepted = 1.0, False
        while alpha > 1e-6:
            trial = np.clip(w + alpha * dw, lower, upper)
            r_t, g_t = values(trial)
            cost_t = 0.5 * float(r_t @ r_t)
            merit_t = cost_t + rho * float(np.abs(g_t).sum())
            if np.isfinite(merit_t) and merit_t <= merit:
                accepted = True
                break
            alpha *= 0.5
        if not accepted:  # nothing lowers the merit along the step: converged if it predicted
            # no decrease worth having either (rounding), else stuck
            predicted = -float(grad @ dw)
            feasible = np.abs(g).max(initial=0.0) < 1e-6
            return w, iteration, bool(feasible and predicted <= 1e-9 * max(cost, 1e-30))
        mu = max(mu / 10.0, 1e-12) if alpha == 1.0 else min(mu * 2.0, 1e6)
        settled = abs(cost - cost_t) <= 1e-9 * max(cost, 1e-30)
        still = float(np.max(np.abs(alpha * dw[:n_params]), initial=0.0)) < 1e-9
        converged = settled or (alpha == 1.0 and still)
        w, r, g, cost = trial, r_t, g_t, cost_t
        J, G = slopes(w)
        if on_iteration is not None:
            on_iteration(iteration, cost)
        if converged and np.abs(g).max(initial=0.0) < 1e-8:
            return w, iteration, True
    return w, max_iter, False
