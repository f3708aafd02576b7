"""Nonlinear model-predictive control: swing-up and balance in one controller.

Direct multiple shooting on the CasADi model (:func:`ctrlbox.model.furuta.furuta_xdot`, RK4),
solved either by a real-time iteration (one Gauss-Newton SQP step a tick, the QP by a
structure-exploiting solver CasADi ships, HPIPM by default) or by a full ipopt solve a tick (the
slow, exact reference). The terminal cost is the LQR's Riccati solution
(:func:`ctrlbox.controllers.lqr.lqr_gain`), so that near upright the controller is the LQR.

The optimal-control problem, with ``x = (θ, α, θ̇, α̇)``, ``α = 0`` hanging, on a grid of
``horizon`` intervals of ``dt`` seconds (each input held over its interval)::

    min  Σₖ [ qθ θₖ² + qα 2(1 + cos αₖ) + qθ̇ θ̇ₖ² + qα̇ α̇ₖ² + R uₖ² + ρ₁ sₖ + ρ₂ sₖ² ] + V(x_N)
    s.t. x₀ = x̂ (the state estimate),  xₖ₊₁ = RK4(xₖ, uₖ, dt),
         |uₖ| ≤ voltage limit (hard),  |θₖ| ≤ arm_limit + sₖ,  sₖ ≥ 0 (soft, slack sₖ),
    V(x) = eᵀ S e + S_αα (1 + cos α)²,  e = (θ, −sin α, θ̇, α̇),

S the discrete Riccati solution for (Q, R) at ``dt``. ``2(1 + cos α)`` is ``(α − π)²`` to
second order at upright and periodic, so the cost needs no angle wrapping and every upright is a
minimum; V equals ``(θ, α − π, θ̇, α̇) S (…)ᵀ`` to second order and is >= 0 everywhere.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, ClassVar

import casadi as ca
import numpy as np

import ctrlbox.values as values
from ctrlbox.controllers.base import (
    ControlContext,
    ControllerBase,
    ControllerError,
    as_batch,
)
from ctrlbox.controllers.lqr import LQRController, lqr_gain
from ctrlbox.model.furuta import Buffered, furuta_xdot, rk4

# The QP solvers the real-time iteration can use (``casadi.has_conic`` decides what is there).
# hpipm exploits the stage structure of the problem (a Riccati recursion); the others see a
# sparse QP. (fatrop's conic interface stops on an internal assertion in CasADi 3.8 here.)
QP_SOLVERS = ("hpipm", "osqp", "qrqp", "proxqp")
# Per stage: the state, and (voltage, arm-limit slack). The slack costs HPIPM about half its
# time (it is the stage's only general constraint): with the excess as a hinge in the cost
# instead (NU = 1, no general constraint) HPIPM took 2 iterations a tick, not 4-5, but the
# Gauss-Newton step does not see a limit the arm has not reached yet: iterated from
# (0.3, π − 0.3, 1, −2) RTI settled on a plan of cost 1,862 where ipopt's has 819, the arm
# went past the soft limit, and a swing-up fell back once (tests/core/test_mpc.py).
NX, NU = 4, 2
# An episode starting within HANGING = (rad, rad/s) of hanging at rest starts from the
# controller's swing-up plan (solved once, COLD_MAX_ITER ipopt iterations at most).
HANGING = (0.2, 1.0)
COLD_MAX_ITER = 3000
DEFECT_TOL = 0.05  # rad, rad/s: the most a plan's first interval may miss the model by
FEAS_TOL = 1e-6  # a QP step (RTI) or an iterate (ipopt) must meet its constraints this closely
HPIPM_MU0 = 1.0  # HPIPM's initial barrier parameter (see _build)
QP_TOL = 1e-7  # the QP solvers' tolerances (a Newton-type step's residuals: plenty for RTI)


@dataclass(frozen=True)
class MPCOptions(values.Checked):
    """Options of :class:`MPCController`.

    horizon : shooting intervals, >= 1 (the plan covers ``horizon · dt`` seconds).
    dt : length of a shooting interval, s; the input is held over it. Each tick re-plans and
        applies the first input for one control period (4 ms).
    solver : ``rti`` (one SQP step a tick, real time) or ``ipopt`` (solved to convergence
        each tick: the slow, exact reference).
    qp : QP solver of ``rti``: hpipm (exploits the stage structure), osqp, qrqp, proxqp.
    Q : stage weights (θ, α, θ̇, α̇), 1/rad² and s²/rad², each >= 0; the α weight multiplies
        2(1 + cos α), ≈ (α − π)² near upright.
    R : input weight, 1/V², > 0.
    arm_limit : soft arm limit |θ| <= arm_limit + slack, rad.
    arm_penalty : weight ρ₁ of the slack (per rad; ρ₂ = arm_penalty², per rad²).
    substeps : RK4 steps per shooting interval.
    max_iter : ipopt iterations a tick.
    qp_iter : iterations of the QP solver a SQP step (rti; osqp gets 100 times as many).
    max_time : wall-clock budget of one ipopt solve, s (0: none).
    warmup_iter : SQP iterations of ``rti`` on an episode's first tick (no plan to shift).
    codegen : compile the QP's preparation (rti) to C (needs a C compiler).
    capture : fallback region, degrees from upright: a failed solve there gets the LQR's
        command, and 0 V elsewhere.
    """

    horizon: int = values.field(50, 1, 1000)
    dt: float = values.field(0.02, 0.0, 1.0, low_open=True)
    solver: str = values.field("rti", choices=("rti", "ipopt"))
    qp: str = values.field("hpipm", choices=QP_SOLVERS)
    Q: tuple[float, ...] = values.field((0.1, 1.0, 0.02, 0.005), 0.0, size=4)
    R: float = values.field(0.003, 0.0, low_open=True)
    arm_limit: float = values.field(0.9, 0.0, low_open=True)
    arm_penalty: float = values.field(10.0, 0.0)
    substeps: int = values.field(1, 1, 50)
    max_iter: int = values.field(100, 1, 100000)
    qp_iter: int = values.field(30, 1, 10000)
    max_time: float = values.field(0.0, 0.0)
    warmup_iter: int = values.field(10, 0, 1000)
    codegen: bool = False
    capture: float = values.field(30.0, 0.0, 180.0)


class MPCController(ControllerBase):
    """Nonlinear MPC (multiple shooting, RTI or ipopt): swings up and balances.

    Law
    ---
    Each tick solves (rti: one Gauss-Newton SQP step; ipopt: to convergence) the problem of
    the module docstring from the state estimate, warm-started from the last plan shifted by
    one control period, and applies its first input. Stage cost ``qθ θ² + qα 2(1+cos α) + qθ̇
    θ̇² + qα̇ α̇² + R u²``, terminal cost from the LQR's Riccati solution, |u| <= the voltage
    limit (hard), |θ| <= arm_limit (soft, slack penalty). Defaults: the task's own cost
    weights (Q = 0.1, 1, 0.02, 0.005; R = 0.003), a 1 s plan (50 × 20 ms) that covers a whole
    swing-up. Near upright with small deviations it equals the discrete LQR at ``dt`` for the
    same Q, R.

    Where it is valid: from hanging at rest (an episode there starts from a swing-up plan
    that ipopt solves once per controller, before the first episode of the swing-up task),
    near upright (a cold start there takes ``warmup_iter`` SQP steps from the held state),
    and along the trajectories it drives itself. It may fail to take over an arbitrary
    fast state cold; as a handover's stabilizer it catches energy pumping's arrival. Near
    upright a plan must end at the upright the pendulum is at, or it is dropped.

    Failure: a solve short of its tolerance within its budget (``max_iter``, ``qp_iter``,
    ``max_time``) whose result is feasible (constraints met to 1e-6) applies that result,
    counted as unconverged; a result that is infeasible or not finite, a solver error, a NaN
    estimate, or a plan whose first interval misses the model by over 0.05, falls back to
    the ``lqr`` controller's command within ``capture`` degrees of upright and to 0 V
    elsewhere, counted as a fallback. Counts and solve times: :meth:`stats`. Nothing raises
    mid-run.

    Options
    -------
    See :class:`MPCOptions`: horizon, dt, solver, qp, Q, R, arm_limit, arm_penalty, substeps,
    max_iter, qp_iter, max_time, warmup_iter, codegen, capture.
    """

    name: ClassVar[str] = "mpc"
    Options: ClassVar[type] = MPCOptions

    def __init__(self, ctx: ControlContext, **options: Any) -> None:
        super().__init__(ctx, **options)
        o: MPCOptions = self.options
        if ctx.model is None:
            raise ControllerError("mpc needs the Furuta model (tasks swingup, stabilize)")
        if o.solver == "rti" and not ca.has_conic(o.qp):
            raise ControllerError(f"QP solver {o.qp!r} is not in this CasADi; try -o qp=hpipm")
        if o.solver == "ipopt" and not ca.has_nlpsol("ipopt"):
            raise ControllerError("ipopt is not in this CasADi; use -o solver=rti")
        self.u_max = float(ctx.model.params.voltage_limit)
        self.N = o.horizon
        self.nw = self.N * (NX + NU) + NX
        # The terminal cost: the LQR's design at the shooting interval, same weights.
        A, B = ctx.model.linearize(ctx.model.upright, 0.0)
        K, self.S, _ = lqr_gain(A, B, np.diag(o.Q), np.array([[o.R]]), o.dt)
        self.K_dt = K.reshape(NX)
        # The fallback near upright: the `lqr` controller as the command line builds it.
        self.lqr = LQRController(ctx)
        self._build()
        self._shift_matrices()
        self.solves = 0
        self.unconverged = 0
        self.fallbacks = 0
        self.solve_us: list[float] = []
        self.feedback_us: list[float] = []
        self.reset(1)

    # ------------------------------------------------------------------ problem
    def _build(self) -> None:
        o: MPCOptions = self.options
        p = self.ctx.model.params
        x, u = ca.SX.sym("x", NX), ca.SX.sym("u")
        f = ca.Function("f", [x, u], [furuta_xdot(p, x, u)])
        F = ca.Function("F", [x, u], [rk4(f, x, u, o.dt, o.substeps)])
        self.first = Buffered(F)
        q = np.sqrt(np.asarray(o.Q, float))
        r_stage = ca.vertcat(
            q[0] * x[0], q[1] * 2 * ca.cos(x[1] / 2), q[2] * x[2], q[3] * x[3], math.sqrt(o.R) * u
        )
        stage = ca.Function("stage", [x, u], [r_stage])
        L = np.linalg.cholesky(self.S + 1e-12 * np.eye(NX))  # S = L Lᵀ
        e = ca.vertcat(x[0], -ca.sin(x[1]), x[2], x[3])
        r_term = ca.vertcat(L.T @ e, math.sqrt(self.S[1, 1]) * (1 + ca.cos(x[1])))
        term = ca.Function("term", [x], [r_term])

        w = ca.SX.sym("w", self.nw)
        res, lin, g = [], 0, []
        for k in range(self.N):
            i = k * (NX + NU)
            xk, uk, sk = w[i : i + NX], w[i + NX], w[i + NX + 1]
            xk1 = w[i + NX + NU : i + 2 * NX + NU]
            res += [stage(xk, uk), o.arm_penalty * sk]
            lin += o.arm_penalty * sk
            # hpipm/fatrop order: the gap of stage k, then stage k's own constraints.
            g += [F(xk, uk) - xk1, xk[0] - sk, xk[0] + sk]
        res.append(term(w[-NX:]))
        res, g = ca.vertcat(*res), ca.vertcat(*g)
        cost = ca.sumsqr(res) + lin
        self.lbg = np.tile([0.0] * NX + [-np.inf, -o.arm_limit], self.N)
        self.ubg = np.tile([0.0] * NX + [o.arm_limit, np.inf], self.N)
        self.lbw = np.tile([-np.inf] * NX + [-self.u_max, 0.0], self.N + 1)[: self.nw]
        self.ubw = np.tile([np.inf] * NX + [self.u_max, np.inf], self.N + 1)[: self.nw]
        self.iu = np.arange(self.N) * (NX + NU) + NX  # indices of the voltages in w

        self._nlp_expr = {"x": w, "f": cost, "g": g}
        self._cold_plan: np.ndarray | None = None
        if o.solver == "ipopt":
            self.nlp = self._ipopt_solver(o.max_iter, o.max_time, warm=True)
            return
        J = ca.jacobian(res, w)
        H = 2 * ca.mtimes(J.T, J)
        grad = ca.gradient(cost, w)
        Ag = ca.jacobian(g, w)
        # The preparation returns every input of the QP, as DMs of the QP's sparsity, but the
        # first state's bounds, which the feedback sets: each conversion between numpy and
        # CasADi costs 10-40 µs here, and a step had nine.
        DM = ca.DM
        qp_bounds = [DM(self.lbg) - g, DM(self.ubg) - g, DM(self.lbw) - w, DM(self.ubw) - w]
        prep = ca.Function("mpc_prep", [w], [H, grad, Ag, *qp_bounds])
        if o.codegen:
            from ctrlbox.model.codegen import compile_function

            try:
                prep = compile_function(prep)
            except RuntimeError as exc:
                raise ControllerError(f"mpc codegen: {exc}") from None
        self.prep = prep
        qp_opts: dict[str, Any] = {"error_on_fail": False}
        if o.qp == "hpipm":
            qp_opts.update(
                N=self.N, nx=[NX] * (self.N + 1), nu=[NU] * self.N + [0], ng=[2] * self.N + [0]
            )
            # CasADi hands HPIPM every bound, infinite ones as ±inf (1e8 by default): so far
            # away, their duals never reach HPIPM's tolerance and it stalls at its iteration
            # limit. ±1e4 (rad, rad/s, V on a step) is as inactive and converges in ~5.
            qp_opts["inf"] = 1e4
            tol = {f"res_{k}_max": QP_TOL for k in "gbdm"}  # stationarity, eq., ineq., compl.
            # (speed_abs is ~25 % faster, but its steps were 2.5e-3 off ipopt's plan after the
            # SQP steps of tests/core/test_mpc.py's far-from-upright start; speed's are not.)
            qp_opts["hpipm"] = {"iter_max": o.qp_iter, "mode": "speed", **tol}
        elif o.qp == "osqp":
            osqp = {"eps_abs": QP_TOL, "eps_rel": QP_TOL, "max_iter": 100 * o.qp_iter}
            qp_opts["osqp"] = {"verbose": False, "polish": True, **osqp}
        elif o.qp == "qrqp":
            qp_opts.update(print_iter=False, print_header=False, max_iter=o.qp_iter)
        elif o.qp == "proxqp":
            qp_opts["proxqp"] = {"max_iter": o.qp_iter, "eps_abs": QP_TOL}
        self.qp = ca.conic("mpc_qp", o.qp, {"h": H.sparsity(), "a": Ag.sparsity()}, qp_opts)
        # A tick on a shifted plan (not a cold start) solves a QP near the last one, whose
        # duals are small: HPIPM's first barrier value (mu0; its default takes the iterations
        # that 10 takes, 100 one more) is far above them and costs it a step or two; 1 takes
        # 4-5 a tick instead of 6 (swing-up and stabilize, N = 50), the same steps. A cold
        # start keeps the default (with 1 it fell back 83 times at a handover's capture, not 4).
        self.qp_warm = self.qp
        if o.qp == "hpipm":
            warm = {**qp_opts, "hpipm": {**qp_opts["hpipm"], "mu0": HPIPM_MU0}}
            self.qp_warm = ca.conic(
                "mpc_qp_warm", o.qp, {"h": H.sparsity(), "a": Ag.sparsity()}, warm
            )
        # A QP step is applied when it is finite and feasible for the QP's constraints to
        # FEAS_TOL (whatever the solver's status says; short of its tolerance it is counted).
        dw, Asym = ca.SX.sym("dw", self.nw), ca.SX.sym("A", Ag.sparsity())
        lba, uba, lbx, ubx = (ca.SX.sym(n, v.numel()) for n, v in
                              (("lba", g), ("uba", g), ("lbx", w), ("ubx", w)))  # fmt: skip
        Adw = ca.mtimes(Asym, dw)
        viol = ca.mmax(
            ca.vertcat(
                ca.fmax(lba - Adw, 0), ca.fmax(Adw - uba, 0),
                ca.fmax(lbx - dw, 0), ca.fmax(dw - ubx, 0),
            )
        )  # fmt: skip
        self.check = ca.Function("mpc_check", [dw, Asym, lba, uba, lbx, ubx], [viol])
        assert self.qp.name_in()[:7] == ["h", "g", "a", "lba", "uba", "lbx", "ubx"]
        self._qp_rest = [ca.DM()] * (self.qp.n_in() - 7)  # x0, lam_x0, lam_a0, q, p: unused

    def _ipopt_solver(self, max_iter: int, max_time: float, warm: bool) -> ca.Function:
        ipopt: dict[str, Any] = {"print_level": 0, "sb": "yes", "max_iter": max_iter, "tol": 1e-8}
        if warm:  # from the shifted plan and its multipliers: start near the solution
            ipopt.update(warm_start_init_point="yes", mu_init=1e-3)
        if max_time > 0:
            ipopt["max_wall_time"] = max_time
        opts = {"ipopt": ipopt, "print_time": False, "error_on_fail": False}
        return ca.nlpsol("mpc_ipopt", "ipopt", self._nlp_expr, opts)

    def swingup_plan(self) -> np.ndarray:
        """The plan from hanging at rest: ipopt from the held state, once per controller.

        Hanging at rest is a stationary point of the problem (no gradient leads away from it),
        so neither a held-state guess nor a Gauss-Newton step starts a swing-up there. This plan
        (α = 0.01 rad, to break the symmetry) is the cold start of every episode that starts
        near hanging; RTI then corrects it for the actual state from the first tick on.
        """
        if self._cold_plan is None:
            x0 = np.array([0.0, 0.01, 0.0, 0.0])
            w0 = self._held(x0)
            lbw, ubw = self.lbw.copy(), self.ubw.copy()
            lbw[:NX] = ubw[:NX] = x0
            nlp = self._ipopt_solver(COLD_MAX_ITER, 0.0, warm=False)
            sol = nlp(x0=w0, lbx=lbw, ubx=ubw, lbg=self.lbg, ubg=self.ubg)
            self._cold_plan = np.asarray(sol["x"]).reshape(-1)
            if not nlp.stats().get("success", False):
                self._cold_plan = w0  # no plan found: start from the held state
        return self._cold_plan

    def _held(self, x: np.ndarray) -> np.ndarray:
        w = np.zeros(self.nw)
        w[: self.N * (NX + NU)].reshape(self.N, NX + NU)[:, :NX] = x
        w[-NX:] = x
        return w

    def _shift_matrices(self) -> None:
        """Linear interpolation of the plan at one control period later (held at its end)."""
        sigma = self.ctx.dt / self.options.dt
        N = self.N

        def interp(n_nodes: int) -> np.ndarray:
            P = np.zeros((n_nodes, n_nodes))
            for k in range(n_nodes):
                t = min(k + sigma, n_nodes - 1)
                lo = math.floor(t)
                hi = min(lo + 1, n_nodes - 1)
                P[k, lo] += 1 - (t - lo)
                P[k, hi] += t - lo
            return P

        self._Px, self._Pu = interp(N + 1), interp(N)

    # ------------------------------------------------------------------ episodes
    def reset(self, batch_size: int = 1) -> None:
        # The swing-up task's cold start is solved here, before a rig streams its states.
        if self.ctx.task == "swingup":
            self.swingup_plan()
        self.plans: list[np.ndarray | None] = [None] * batch_size
        self.lams: list[tuple[np.ndarray, np.ndarray] | None] = [None] * batch_size

    def stats(self) -> dict[str, Any]:
        """Counts of solves, unconverged (feasible iterate applied) and fallback commands, and
        solve time (µs) percentiles: the whole tick, and its feedback phase (rti)."""
        from ctrlbox.results import percentiles

        return {
            "mpc_solves": self.solves,
            "mpc_unconverged": self.unconverged,
            "mpc_fallbacks": self.fallbacks,
            "mpc_solve_us": percentiles([np.asarray(self.solve_us)]),
            "mpc_feedback_us": percentiles([np.asarray(self.feedback_us)]),
        }

    def __call__(self, x: np.ndarray, reward: np.ndarray | None = None) -> np.ndarray:
        x = as_batch(x)
        if len(self.plans) != x.shape[0]:
            self.reset(x.shape[0])
        u = np.empty(x.shape[0])
        for b in range(x.shape[0]):
            u[b] = self._tick(b, x[b])
        return u

    def _tick(self, b: int, x: np.ndarray) -> float:
        clock = time.perf_counter_ns
        t0 = clock()
        self.solves += 1
        u = None
        if np.all(np.isfinite(x)):  # a lost estimate (NaN) is not solved for
            try:
                u = self._ipopt(b, x) if self.options.solver == "ipopt" else self._rti(b, x)
            except (RuntimeError, ValueError, FloatingPointError, np.linalg.LinAlgError):
                u = None  # a solver's own error: never an exception mid-run
        if u is None or not math.isfinite(u):
            self.fallbacks += 1
            self.plans[b] = None  # start the next tick cold
            u = self._fallback(x)
        self.solve_us.append((clock() - t0) / 1e3)
        return float(min(max(u, -self.u_max), self.u_max))

    def _near_upright(self, x: np.ndarray) -> bool:
        err = abs(math.remainder(x[1] - math.pi, 2 * math.pi))  # False for NaN
        return err < math.radians(self.options.capture)

    def _fallback(self, x: np.ndarray) -> float:
        if np.all(np.isfinite(x)) and self._near_upright(x):
            return float(self.lqr(x)[0])
        return 0.0

    def _guess(self, b: int, x: np.ndarray) -> np.ndarray:
        """The warm start: the last plan one control period on, or the state held (cold)."""
        plan = self.plans[b]
        if plan is None:
            hanging = abs(math.remainder(x[1], 2 * math.pi)) < HANGING[0]
            if hanging and abs(x[0]) < HANGING[0] and np.all(np.abs(x[2:]) < HANGING[1]):
                w = self.swingup_plan().copy()
                w[1 : self.nw : NX + NU] += 2 * math.pi * round(x[1] / (2 * math.pi))
                return w
            return self._held(x)
        X = np.vstack([plan[: self.N * (NX + NU)].reshape(self.N, NX + NU)[:, :NX], plan[-NX:]])
        U = plan[: self.N * (NX + NU)].reshape(self.N, NX + NU)[:, NX:]
        X, U = self._Px @ X, self._Pu @ U
        w = np.empty(self.nw)
        w[: self.N * (NX + NU)] = np.hstack([X[:-1], U]).reshape(-1)
        w[-NX:] = X[-1]
        return w

    # ------------------------------------------------------------------ solvers
    def _rti(self, b: int, x: np.ndarray) -> float | None:
        self._keep_local(b, x)
        w = self._guess(b, x)
        x = self._follow(w, x)
        cold = self.plans[b] is None
        iters = 1 + (self.options.warmup_iter if cold else 0)
        converged = True
        for _ in range(iters):
            step = self._sqp_step(w, x, self.qp if cold else self.qp_warm)
            if step is None:
                return None
            w = w + step[0]
            converged &= step[1]
        if not converged:
            self.unconverged += 1
        self.plans[b] = w
        # The plan's first interval must agree with the model (RTI takes full steps, and from
        # a poor guess, e.g. a stabilizer's plan while a swing-up drove, its first steps can
        # be far off): otherwise fall back this tick and let the next ticks improve the plan.
        fc = self.first
        fc.args[0][:] = w[:NX]
        fc.args[1][0] = w[NX]
        fc()
        if not np.max(np.abs(fc.res[0] - w[NX + NU : 2 * NX + NU])) <= DEFECT_TOL:
            self.fallbacks += 1
            return self._fallback(x)
        return float(w[NX])

    def _sqp_step(
        self, w: np.ndarray, x: np.ndarray, qp: ca.Function
    ) -> tuple[np.ndarray, bool] | None:
        """One Gauss-Newton SQP step from ``w`` with x₀ = ``x``: preparation, then feedback.

        Returns the step and whether the QP solver met its tolerance, or None when the step
        is not finite or not feasible for the QP's constraints.
        """
        # preparation: the QP at the plan, which the new estimate does not enter
        H, grad, A, lba, uba, lbx, ubx = self.prep.call([ca.DM(w)])
        t1 = time.perf_counter_ns()
        first = ca.DM(x - w[:NX])  # feedback: the estimate enters here only
        lbx[:NX] = first
        ubx[:NX] = first
        # (A list of inputs is converted faster than a dict: ~0.3 ms a call at N = 50.)
        sol = qp.call([H, grad, A, lba, uba, lbx, ubx, *self._qp_rest])
        self.feedback_us.append((time.perf_counter_ns() - t1) / 1e3)
        dw = np.array(sol[0].nonzeros())
        viol = float(self.check.call([sol[0], A, lba, uba, lbx, ubx])[0])
        if not viol <= FEAS_TOL or not np.all(np.isfinite(dw)):  # NaN too
            return None
        return dw, bool(qp.stats().get("success", False))

    def _follow(self, w: np.ndarray, x: np.ndarray) -> np.ndarray:
        """The estimate with α moved by whole turns next to the plan's (costs are periodic)."""
        x = x.copy()
        x[1] += 2 * math.pi * round((w[1] - x[1]) / (2 * math.pi))
        return x

    def _keep_local(self, b: int, x: np.ndarray) -> None:
        """Near upright the plan must end at the upright the pendulum is at: a plan that swings
        through another (a warm start from elsewhere: a stabilizer's plan while a swing-up
        drove) is dropped, and the tick starts cold from the held state."""
        plan = self.plans[b]
        if plan is None or not self._near_upright(x):
            return
        end = plan[-NX + 1] - 2 * math.pi * round((plan[1] - x[1]) / (2 * math.pi))
        if abs(end - x[1] + math.remainder(x[1] - math.pi, 2 * math.pi)) > math.radians(
            self.options.capture
        ):
            self.plans[b] = None

    def _ipopt(self, b: int, x: np.ndarray) -> float | None:
        self._keep_local(b, x)
        w0 = self._guess(b, x)
        x = self._follow(w0, x)
        lbw, ubw = self.lbw.copy(), self.ubw.copy()
        lbw[:NX] = ubw[:NX] = x
        w0[:NX] = x
        kw: dict[str, Any] = {}
        if self.lams[b] is not None and self.plans[b] is not None:
            kw = {"lam_x0": self.lams[b][0], "lam_g0": self.lams[b][1]}
        sol = self.nlp(x0=w0, lbx=lbw, ubx=ubw, lbg=self.lbg, ubg=self.ubg, **kw)
        w = np.asarray(sol["x"]).reshape(-1)
        if not self.nlp.stats().get("success", False):
            gv = np.asarray(sol["g"]).reshape(-1)
            viol = max(
                float(np.max(np.maximum(self.lbg - gv, 0.0) + np.maximum(gv - self.ubg, 0.0))),
                float(np.max(np.maximum(lbw - w, 0.0) + np.maximum(w - ubw, 0.0))),
            )
            if not viol <= FEAS_TOL:  # NaN too
                return None
            self.unconverged += 1
        self.plans[b] = w
        self.lams[b] = (np.asarray(sol["lam_x"]).reshape(-1), np.asarray(sol["lam_g"]).ravel())
        return float(w[NX])
