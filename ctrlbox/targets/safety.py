"""What stands between a controller and the motor on every target: the paper's soft arm limit and
the voltage clamp. The simulator (:mod:`ctrlbox.targets.sim`), the rig (:mod:`ctrlbox.hw.target`)
and the gymnasium environments (:mod:`ctrlbox.tasks.envs`) apply this one law.

When |θ| > 1 rad and the arm moves outward, the controller's command is replaced by
``−10 V/rad · (|θ| − 1) · sign θ``; the result is clipped to ±``voltage_limit``.
"""

from __future__ import annotations

import math

import numpy as np

ARM_SOFT_LIMIT = 1.0  # rad
ARM_LIMIT_GAIN = 10.0  # V/rad
VOLTAGE_LIMIT = 5.0  # V, the paper's rig (FurutaParams.voltage_limit)


def soft_arm_limit(
    x: np.ndarray, u: np.ndarray, voltage_limit: float = VOLTAGE_LIMIT
) -> np.ndarray:
    """The commands (B,) that reach the motors for states ``x`` (B, 4) and commands ``u`` (B,)."""
    x = np.atleast_2d(x)
    u = np.asarray(u, dtype=float).reshape(-1)
    theta, theta_dot = x[:, 0], x[:, 2]
    outward = (np.abs(theta) > ARM_SOFT_LIMIT) & (theta * theta_dot > 0)
    pushback = -ARM_LIMIT_GAIN * (np.abs(theta) - ARM_SOFT_LIMIT) * np.sign(theta)
    return np.clip(np.where(outward, pushback, u), -voltage_limit, voltage_limit)


def motor_voltage(
    theta: float, theta_dot: float, u: float, voltage_limit: float = VOLTAGE_LIMIT
) -> float:
    """:func:`soft_arm_limit` of one state, in floats (an environment's step: numpy's batch form
    costs several µs for one state, more than the physics step)."""
    abs_theta = abs(theta)
    if abs_theta > ARM_SOFT_LIMIT and theta * theta_dot > 0.0:
        u = -ARM_LIMIT_GAIN * (abs_theta - ARM_SOFT_LIMIT) * math.copysign(1.0, theta)
    return min(max(u, -voltage_limit), voltage_limit)
