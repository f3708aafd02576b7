"""Discrete-time LQR for MuJoCo's ``InvertedPendulum-v5`` (task ``inverted-pendulum``), designed
on a linearization of the environment's own MuJoCo model."""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

import ctrlbox.values as values
from ctrlbox.controllers.base import ControlContext, ControllerBase, ControllerError


@dataclass(frozen=True)
class InvPendLQROptions(values.Checked):
    """Options of :class:`InvPendLQR`.

    Q : diagonal of the state weight (x, φ, ẋ, φ̇), in 1/m², 1/rad², s²/m², s²/rad².
    R : input weight, per unit of the motor's control squared (the control is ±3).
    fd_step : MuJoCo time step (s) of the finite-difference linearization (see the law).
    """

    Q: tuple[float, ...] = values.field((1.0, 1.0, 1.0, 1.0), 0.0, size=4)
    R: float = values.field(0.1, 0.0, low_open=True)
    fd_step: float = values.field(1e-5, 0.0, 0.01, low_open=True)


class InvPendLQR(ControllerBase):
    """InvertedPendulum-v5 stabilizer: discrete LQR on MuJoCo's linearization about upright.

    Input
    -----
    The environment's observation ``(x, φ, ẋ, φ̇)`` (B, 4): cart position (m), pole angle (rad,
    0 upright), their rates; output: the motor's control (B,) (the task clips it to ±3).

    Law
    ---
    ``u = −K (x, φ, ẋ, φ̇)``, K from python-control's ``dlqr(Ad, Bd, Q, R)``. ``(Ad, Bd)`` is the
    model of one environment step (two MuJoCo steps of 0.02 s, the control held): MuJoCo's
    ``mjd_transitionFD`` linearizes the environment's model about qpos = qvel = 0, ctrl = 0, with
    centred differences. ``mjd_transitionFD`` does not support the RK4 integrator the environment
    uses, so it runs on a copy of the model with MuJoCo's Euler integrator at ``fd_step``
    (1e-5 s), which gives the continuous-time ``(A, B) = ((A₁ − I)/h, B₁/h)`` to O(h); these are
    discretized with a zero-order hold at the environment's dt (``control.c2d``). Against finite
    differences of the environment's own step, ``Ad`` and ``Bd`` agree to 2e-5.

    Valid near upright (|φ| well inside the 0.2 rad at which the episode ends): 30 episodes
    all return 1000.
    """

    name: ClassVar[str] = "invpend-lqr"
    Options: ClassVar[type] = InvPendLQROptions
    tasks: ClassVar[tuple[str, ...]] = ("inverted-pendulum",)

    def __init__(self, ctx: ControlContext, **options: object) -> None:
        if ctx.task is not None and ctx.task not in self.tasks:
            raise ControllerError(f"{self.name} runs on task {self.tasks[0]}, not on {ctx.task!r}")
        super().__init__(ctx, **options)
        opts: InvPendLQROptions = self.options
        import control  # imports matplotlib: only pay for it when an LQR is designed

        self.Ad, self.Bd, self.dt = linearize_inverted_pendulum(opts.fd_step)
        Q, R = np.diag(opts.Q), np.array([[opts.R]])
        K, _, poles = control.dlqr(self.Ad, self.Bd, Q, R)
        self.K = np.asarray(K, dtype=float).reshape(4)
        self.closed_loop_poles = np.asarray(poles)

    def __call__(self, x: np.ndarray, reward: np.ndarray | None = None) -> np.ndarray:
        return -(values.as_rows(x, 4, f"{self.name}'s observation", ControllerError) @ self.K)


def linearize_inverted_pendulum(fd_step: float = 1e-5) -> tuple[np.ndarray, np.ndarray, float]:
    """``(Ad, Bd, dt)``: the InvertedPendulum-v5 environment step linearized about upright.

    State ``(x, φ, ẋ, φ̇)`` (MuJoCo's tangent state: qpos then qvel), input the control.
    """
    import control
    import gymnasium as gym
    import mujoco

    env: Any = gym.make("InvertedPendulum-v5").unwrapped
    try:
        model, dt = copy.deepcopy(env.model), float(env.dt)
    finally:
        env.close()
    model.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    model.opt.timestep = fd_step
    data = mujoco.MjData(model)  # qpos = qvel = 0 (the model's qpos0), ctrl = 0
    mujoco.mj_forward(model, data)
    n = 2 * model.nv + model.na
    A1, B1 = np.zeros((n, n)), np.zeros((n, model.nu))
    mujoco.mjd_transitionFD(model, data, 1e-6, True, A1, B1, None, None)
    A, B = (A1 - np.eye(n)) / fd_step, B1 / fd_step
    sysd = control.c2d(control.ss(A, B, np.eye(n), np.zeros((n, model.nu))), dt, "zoh")
    return np.asarray(sysd.A), np.asarray(sysd.B), dt
