"""Energy swing-up with an LQR catch for gymnasium's ``Pendulum-v1`` (task ``pendulum``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

import ctrlbox.values as values
from ctrlbox.controllers.base import ControlContext, ControllerBase, ControllerError


@dataclass(frozen=True)
class PendulumEnergyOptions(values.Checked):
    """Options of :class:`PendulumEnergy`.

    Q : diagonal of the LQR's state weight (θ, θ̇), in 1/rad² and s²/rad². The default is the
        task's own reward, −(θ² + 0.1 θ̇² + 0.001 u²), so near upright the LQR is the optimal
        controller of the linearized task.
    R : the LQR's input weight, 1/(N·m)² (default 0.001, the reward's).
    k : energy gain, N·m per (J·rad/s). Large values make the pump bang-bang (±max torque).
    catch_angle : |θ| (rad) below which the LQR takes over from the pump. 0.4 rad: there
        gravity's torque (m g l/2 · sin 0.4 = 1.95 N·m) is still within the 2 N·m the motor has.
    Er : the energy the pump drives to, J (0: the upright at rest).
    """

    Q: tuple[float, ...] = values.field((1.0, 0.1), 0.0, size=2)
    R: float = values.field(0.001, 0.0, low_open=True)
    k: float = values.field(10.0, 0.0)
    catch_angle: float = values.field(0.4, 0.0, 3.15, low_open=True)
    Er: float = 0.0


class PendulumEnergy(ControllerBase):
    """Pendulum-v1 swing-up: pump the energy to the upright value, catch with an LQR.

    Input
    -----
    The environment's observation ``(cos θ, sin θ, θ̇)`` (B, 3), θ = 0 upright; output: torque
    (B,), N·m (the task clips it to ±2).

    Law
    ---
    With J = m l²/3 (a rod about its end) and θ = atan2(sin θ, cos θ):
    ``E = ½ J θ̇² + m g (l/2)(cos θ − 1)`` (0 upright at rest, −m g l hanging at rest), and since
    ``dE/dt = u θ̇``:

    - pump, |θ| ≥ catch_angle: ``u = sat_±max(k (Er − E) θ̇)`` (θ̇ = 0 counts as +1, so it starts
      from rest), which drives E to Er;
    - catch, |θ| < catch_angle: ``u = −K (θ, θ̇)``, K from python-control's ``lqr`` on the
      linearization about upright, ``A = [[0, 1], [3g/(2l), 0]]``, ``B = [[0], [3/(m l²)]]``
      (continuous time; the environment's θ̈ = 3g/(2l) sin θ + 3u/(m l²)).

    g, m, l and the torque limit are read from the ``Pendulum-v1`` environment (g = 10 m/s²,
    m = 1 kg, l = 1 m, 2 N·m). Valid for that environment: 30 episodes return −135.5 ± 83.8
    (worst −329; a start near hanging costs two or three pumps).
    """

    name: ClassVar[str] = "pendulum-energy"
    Options: ClassVar[type] = PendulumEnergyOptions
    tasks: ClassVar[tuple[str, ...]] = ("pendulum",)

    def __init__(self, ctx: ControlContext, **options: object) -> None:
        if ctx.task is not None and ctx.task not in self.tasks:
            raise ControllerError(f"{self.name} runs on task {self.tasks[0]}, not on {ctx.task!r}")
        super().__init__(ctx, **options)
        opts: PendulumEnergyOptions = self.options
        import control  # imports matplotlib: only pay for it when an LQR is designed

        self.g, self.m, self.l, self.max_torque = pendulum_parameters()
        self.A, self.B = self.linearization()
        K, _, _ = control.lqr(self.A, self.B, np.diag(opts.Q), np.array([[opts.R]]))
        self.K = np.asarray(K, dtype=float).reshape(2)

    def linearization(self) -> tuple[np.ndarray, np.ndarray]:
        """``(A, B)`` of θ̈ = 3g/(2l) sin θ + 3u/(m l²) about upright, state (θ, θ̇)."""
        A = np.array([[0.0, 1.0], [3 * self.g / (2 * self.l), 0.0]])
        B = np.array([[0.0], [3.0 / (self.m * self.l**2)]])
        return A, B

    def energy(self, theta: np.ndarray, theta_dot: np.ndarray) -> np.ndarray:
        """E = ½ J θ̇² + m g (l/2)(cos θ − 1), J."""
        J = self.m * self.l**2 / 3.0
        return 0.5 * J * theta_dot**2 + self.m * self.g * self.l / 2 * (np.cos(theta) - 1.0)

    def __call__(self, x: np.ndarray, reward: np.ndarray | None = None) -> np.ndarray:
        x = values.as_rows(x, 3, f"{self.name}'s observation", ControllerError)
        o: PendulumEnergyOptions = self.options
        theta, theta_dot = np.arctan2(x[:, 1], x[:, 0]), x[:, 2]
        direction = np.where(theta_dot == 0.0, 1.0, theta_dot)
        u_max = self.max_torque
        pump = np.clip(o.k * (o.Er - self.energy(theta, theta_dot)) * direction, -u_max, u_max)
        catch = -(self.K[0] * theta + self.K[1] * theta_dot)
        return np.where(np.abs(theta) < o.catch_angle, catch, pump)


def pendulum_parameters() -> tuple[float, float, float, float]:
    """g (m/s²), m (kg), l (m) and the torque limit (N·m) of gymnasium's ``Pendulum-v1``."""
    import gymnasium as gym

    env = gym.make("Pendulum-v1").unwrapped
    try:
        return float(env.g), float(env.m), float(env.l), float(env.max_torque)
    finally:
        env.close()
