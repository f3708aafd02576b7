"""The Furuta pendulum plant in CasADi: equations of motion, integrators, linearization, energy.

Everything is derived from one symbolic expression of the equations of motion
(docs/architecture.md), built once per parameter set. Calls from Python go through preallocated
CasADi function buffers, so the simulation hot path pays no per-call argument conversion.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import cached_property
from typing import Any

import casadi as ca
import numpy as np

from ctrlbox.model.params import FurutaParams, lumped_coefficients

INTEGRATORS = ("rk4", "euler")
BACKENDS = ("vm", "c", "auto")


def _present(value: float | ca.SX | ca.MX) -> bool:
    """A term is in the expression when its coefficient is a symbol or a nonzero number."""
    return isinstance(value, ca.SX | ca.MX) or bool(value)


def furuta_xdot(params: FurutaParams | Any, x: ca.SX, u: ca.SX) -> ca.SX:
    """Symbolic state derivative of the Furuta pendulum.

    ``params`` is a :class:`FurutaParams` or any object with its fields, some of them CasADi
    symbols (``ctrlbox.identify`` fits them), in which case both Coulomb terms are kept.

    State ``x = (theta, alpha, theta_dot, alpha_dot)`` with ``alpha = 0`` hanging, input ``u`` the
    motor voltage in V. Inertias about the centre of mass, back-EMF included, no inductance;
    viscous damping, and Coulomb friction where the parameters have it (smooth: ``tanh``).
    """
    p = params
    c0, c1, c2, c3, c4 = lumped_coefficients(p)
    _, alpha, theta_dot, alpha_dot = x[0], x[1], x[2], x[3]
    sa, ca_ = ca.sin(alpha), ca.cos(alpha)
    a = c0 + c1 * sa**2
    b = c2 * ca_
    c = c3
    d = a * c - b**2
    tau = p.km * (u - p.km * theta_dot) / p.Rm
    sin_2a = 2 * sa * ca_  # sin 2α from the sines already computed: fewer trig calls per step
    X = tau - p.Dr * theta_dot - (c1 * sin_2a * theta_dot * alpha_dot - c2 * sa * alpha_dot**2)
    Y = -p.Dp * alpha_dot - (-0.5 * c1 * sin_2a * theta_dot**2 + c4 * sa)
    # Coulomb friction, smooth (FurutaParams.Cr, Cp): only where a rig has it, so that without
    # it the expression, and every number computed from it, is the one without the terms.
    if _present(p.Cr):
        X = X - p.Cr * ca.tanh(theta_dot / p.coulomb_speed)
    if _present(p.Cp):
        Y = Y - p.Cp * ca.tanh(alpha_dot / p.coulomb_speed)
    theta_ddot = (c * X - b * Y) / d
    alpha_ddot = (a * Y - b * X) / d
    return ca.vertcat(theta_dot, alpha_dot, theta_ddot, alpha_ddot)


def rk4(f: Callable[[Any, Any], Any], x: Any, u: Any, dt: Any, substeps: int) -> Any:
    """``x`` after ``dt`` at constant ``u`` by classical Runge–Kutta, ``substeps`` steps of
    ``f(x, u) = ẋ`` (CasADi symbols or functions): the one integrator of the model, the MPC and
    the identification."""
    h = dt / substeps
    xn = x
    for _ in range(substeps):
        k1 = f(xn, u)
        k2 = f(xn + h / 2 * k1, u)
        k3 = f(xn + h / 2 * k2, u)
        k4 = f(xn + h * k3, u)
        xn = xn + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return xn


def furuta_energy(params: FurutaParams, x: ca.SX) -> ca.SX:
    """Symbolic total mechanical energy (J) of arm and pendulum, zero hanging at rest.

    ``E = ½ q̇ᵀ M(α) q̇ + c4 (1 − cos α)`` with the mass matrix ``M = [[a, b], [b, c]]`` of the
    equations of motion; without input torque and damping it is conserved.
    """
    c0, c1, c2, c3, c4 = params.coefficients
    alpha, theta_dot, alpha_dot = x[1], x[2], x[3]
    a = c0 + c1 * ca.sin(alpha) ** 2
    b = c2 * ca.cos(alpha)
    kinetic = 0.5 * (a * theta_dot**2 + 2 * b * theta_dot * alpha_dot + c3 * alpha_dot**2)
    return kinetic + c4 * (1 - ca.cos(alpha))


class Buffered:
    """A CasADi function called through preallocated numpy buffers of its inputs' and outputs'
    nonzeros (no argument conversion; for the model's dense functions, every entry, column-major).

    The buffer object and its trigger are kept together: dropping the buffer while keeping the
    trigger crashes CasADi.
    """

    def __init__(self, fn: ca.Function) -> None:
        self.fn = fn
        self.args = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self.res = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        self._buf, self._trigger = fn.buffer()
        for i, a in enumerate(self.args):
            self._buf.set_arg(i, memoryview(a))
        for i, r in enumerate(self.res):
            self._buf.set_res(i, memoryview(r))

    def __call__(self) -> None:
        self._trigger()


class FurutaModel:
    """CasADi model of a Furuta pendulum with numpy in and out.

    Parameters
    ----------
    params : FurutaParams, default the paper's simulation values.
    integrator : ``"rk4"`` (classical Runge–Kutta with ``substeps`` per step, the default) or
        ``"euler"`` (the paper's semi-implicit Euler, one step of ``dt``).
    substeps : RK4 substeps per call of :meth:`step`.
    backend : ``"vm"`` evaluates in CasADi's virtual machine (default, nothing to compile);
        ``"c"`` compiles the step and the ODE to native code once (C compiler needed, cached under
        ``~/.cache/ctrlbox``), several times faster for batched rollouts; ``"auto"`` picks ``"c"``
        when a compiler is found.

    Examples
    --------
    >>> model = FurutaModel()
    >>> A, B = model.linearize(np.array([0.0, np.pi, 0.0, 0.0]), 0.0)
    >>> A.shape, B.shape
    ((4, 4), (4, 1))
    """

    def __init__(
        self,
        params: FurutaParams | None = None,
        integrator: str = "rk4",
        substeps: int = 4,
        backend: str = "vm",
    ) -> None:
        if integrator not in INTEGRATORS:
            raise ValueError(
                f"unknown integrator {integrator!r}; valid integrators: {', '.join(INTEGRATORS)}"
            )
        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; valid backends: {', '.join(BACKENDS)}")
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        self.params = params if params is not None else FurutaParams()
        self.integrator = integrator
        self.substeps = int(substeps)

        x = ca.SX.sym("x", 4)
        u = ca.SX.sym("u")
        dt = ca.SX.sym("dt")
        xdot = furuta_xdot(self.params, x, u)
        self.f_xdot = ca.Function("xdot", [x, u], [xdot], ["x", "u"], ["xdot"])
        self.f_energy = ca.Function("energy", [x], [furuta_energy(self.params, x)], ["x"], ["E"])

        def jacobians(name: str, f: ca.SX) -> ca.Function:
            return ca.Function(
                name, [x, u], [ca.jacobian(f, x), ca.jacobian(f, u)], ["x", "u"], ["A", "B"]
            )

        self.f_jac = jacobians("linearization", xdot)
        # The linearization a design uses leaves the dry friction out (see :meth:`linearize`).
        self.f_jac_viscous = self.f_jac
        if self.params.Cr or self.params.Cp:
            viscous = furuta_xdot(self.params.replace(Cr=0.0, Cp=0.0), x, u)
            self.f_jac_viscous = jacobians("linearization_viscous", viscous)
        if integrator == "rk4":
            xn = rk4(self.f_xdot, x, u, dt, self.substeps)
        else:
            # Semi-implicit (symplectic) Euler: rates first, then angles with the new rates.
            acc = xdot[2:4]
            rates = x[2:4] + dt * acc
            xn = ca.vertcat(x[0:2] + dt * rates, rates)
        self.f_step = ca.Function("step", [x, u, dt], [xn], ["x", "u", "dt"], ["x_next"])
        if backend == "auto":
            from ctrlbox.model.codegen import find_compiler

            backend = "c" if find_compiler() else "vm"
        self.backend = backend
        if backend == "c":
            from ctrlbox.model.codegen import compile_function

            # The same expressions as native code; the symbolic functions stay for analysis.
            self.f_step = compile_function(self.f_step)
            self.f_xdot = compile_function(self.f_xdot)
        self._fast_step = Buffered(self.f_step)
        self._fast_xdot = Buffered(self.f_xdot)
        self._batched: dict[int, Buffered] = {}

    # ------------------------------------------------------------------ single state
    def xdot(self, x: np.ndarray, u: float | np.ndarray) -> np.ndarray:
        """State derivative; ``x`` of shape (4,) or (B, 4), ``u`` scalar or (B,)."""
        x, u, batched = self._check(x, u)
        if not batched:
            fb = self._fast_xdot
            fb.args[0][:] = x
            fb.args[1][0] = u
            fb()
            return fb.res[0].copy()
        return np.asarray(self.f_xdot.map(x.shape[0])(x.T, u[None, :])).T

    def step(self, x: np.ndarray, u: float | np.ndarray, dt: float) -> np.ndarray:
        """State after ``dt`` seconds at constant voltage ``u``; (4,) or batched (B, 4)."""
        x, u, batched = self._check(x, u)
        if not batched:
            fb = self._fast_step
            fb.args[0][:] = x
            fb.args[1][0] = u
            fb.args[2][0] = dt
            fb()
            return fb.res[0].copy()
        return self.step_batch(x, u, dt).copy()

    def step_batch(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        """Step B states at once through one mapped, buffered CasADi call.

        Returns a view of an internal buffer of shape (B, 4): copy it to keep it past the next call.
        """
        n = x.shape[0]
        fb = self._batched.get(n)
        if fb is None:
            fb = self._batched[n] = Buffered(self.f_step.map(n))
        # CasADi stores column-major: the (4, B) input is the row-major (B, 4) array flattened.
        fb.args[0][:] = x.reshape(-1)
        fb.args[1][:] = u
        fb.args[2][:] = dt
        fb()
        return fb.res[0].reshape(n, 4)

    def rollout(self, x0: np.ndarray, u_seq: np.ndarray, dt: float) -> np.ndarray:
        """Open-loop rollouts: ``x0`` (B, 4) or (4,), ``u_seq`` (B, T) or (T,) → (B, T+1, 4)."""
        x0 = np.atleast_2d(np.asarray(x0, dtype=float))
        u_seq = np.atleast_2d(np.asarray(u_seq, dtype=float))
        if x0.shape[1] != 4 or u_seq.shape[0] != x0.shape[0]:
            raise ValueError(
                f"rollout needs x0 (B, 4) and u_seq (B, T); got {x0.shape} and {u_seq.shape}"
            )
        out = np.empty((x0.shape[0], u_seq.shape[1] + 1, 4))
        out[:, 0] = x0
        x = x0
        for t in range(u_seq.shape[1]):
            x = self.step_batch(x, u_seq[:, t], dt)
            out[:, t + 1] = x
        return out

    # ------------------------------------------------------------------ analysis
    def linearize(
        self, x_eq: np.ndarray, u_eq: float = 0.0, dry_friction: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """Continuous-time linearization ``(A, B)`` about ``(x_eq, u_eq)`` from CasADi Jacobians.

        A rig's Coulomb friction (``Cr``, ``Cp``) is left out unless ``dry_friction``: dry
        friction has no derivative at rest, and its smooth law's slope there, ``C / coulomb_speed``,
        is the width's artefact, a damping thousands of times the rig's viscous one. An LQR
        designed on it fails (measured: ``Cr = 2 mN·m`` gave gains up to 38× the frictionless ones,
        and every stabilize episode fell within a second; designed without it, 5.94 on that rig).
        The friction is then a disturbance the feedback rejects, as in a classical design.
        """
        x_eq, u_eq, batched = self._check(x_eq, u_eq)
        if batched:
            raise ValueError("linearize takes one operating point x_eq of shape (4,)")
        jac = self.f_jac if dry_friction else self.f_jac_viscous
        A, B = jac(x_eq, float(u_eq))
        return np.asarray(A, dtype=float), np.asarray(B, dtype=float).reshape(4, 1)

    def energy(self, x: np.ndarray) -> np.ndarray | float:
        """Total mechanical energy (J) of arm and pendulum, zero hanging at rest; (4,) or (B, 4)."""
        x = np.asarray(x, dtype=float)
        if x.shape == (4,):
            return float(self.f_energy(x))
        if x.ndim == 2 and x.shape[1] == 4:
            return np.asarray(self.f_energy.map(x.shape[0])(x.T)).reshape(-1)
        raise ValueError(f"x must have shape (4,) or (B, 4), got {x.shape}")

    @cached_property
    def upright(self) -> np.ndarray:
        """The upright equilibrium ``(0, π, 0, 0)``."""
        return np.array([0.0, np.pi, 0.0, 0.0])

    @staticmethod
    def _check(x: np.ndarray, u: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        if x.shape == (4,):
            if u.size != 1:
                raise ValueError(f"for one state x (4,), u must be a scalar; got shape {u.shape}")
            return x, u.reshape(()), False
        if x.ndim == 2 and x.shape[1] == 4:
            u = np.broadcast_to(u.reshape(-1) if u.ndim else u, (x.shape[0],))
            return np.ascontiguousarray(x), np.ascontiguousarray(u, dtype=float), True
        raise ValueError(f"x must have shape (4,) or (B, 4), got {x.shape}")
