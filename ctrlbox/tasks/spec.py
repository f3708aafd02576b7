"""The task registry, and the Furuta tasks: start distributions, reward, termination box and the
soft arm limit. (The gymnasium tasks are in :mod:`ctrlbox.tasks.gym_tasks`; :class:`Task` says what
every task brings.)

Both tasks run 1500 steps at 250 Hz (6 s). The reward of a step is ``exp(−cost)·dt`` on the state
before the step and the controller's unclipped action, so an episode returns at most 6.0:

    cost = (α mod 2π − π)² + 5e-3 α̇² + 0.1 θ² + 2e-2 θ̇² + 3e-3 u²

An episode ends early when the state leaves the box |θ| ≤ 2, |α| ≤ 4π, |θ̇| ≤ 30, |α̇| ≤ 40.
"""

from __future__ import annotations

import numpy as np

from ctrlbox.tasks.gym_tasks import GYM_TASKS
from ctrlbox.tasks.task import Task

CONTROL_RATE_HZ = 250.0
HORIZON = 1500
STATE_BOUNDS = np.array([2.0, 4 * np.pi, 30.0, 40.0])
ARM_SOFT_LIMIT = 1.0  # rad
ARM_LIMIT_GAIN = 10.0  # V/rad
VOLTAGE_LIMIT = 5.0  # V


def reward(x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """``exp(−cost)·dt`` for states ``x`` (B, 4) and unclipped actions ``u`` (B,)."""
    x = np.atleast_2d(x)
    err_alpha = np.mod(x[:, 1], 2 * np.pi) - np.pi
    cost = (
        err_alpha**2
        + 5e-3 * x[:, 3] ** 2
        + 0.1 * x[:, 0] ** 2
        + 2e-2 * x[:, 2] ** 2
        + 3e-3 * np.asarray(u, dtype=float).reshape(-1) ** 2
    )
    return np.exp(-cost) * dt


def out_of_bounds(x: np.ndarray) -> np.ndarray:
    """True where a state (B, 4) has left the termination box (a NaN state has too)."""
    return ~np.all(np.abs(np.atleast_2d(x)) <= STATE_BOUNDS, axis=1)


def soft_arm_limit(
    x: np.ndarray, u: np.ndarray, voltage_limit: float = VOLTAGE_LIMIT
) -> np.ndarray:
    """The command that reaches the motor: the paper's soft arm limit, then the voltage clamp.

    When |θ| > 1 rad and the arm moves outward, the controller's command is replaced by
    ``−10 V/rad · (|θ| − 1) · sign θ``; the result is clipped to ±``voltage_limit``.
    """
    x = np.atleast_2d(x)
    u = np.asarray(u, dtype=float).reshape(-1)
    theta, theta_dot = x[:, 0], x[:, 2]
    outward = (np.abs(theta) > ARM_SOFT_LIMIT) & (theta * theta_dot > 0)
    pushback = -ARM_LIMIT_GAIN * (np.abs(theta) - ARM_SOFT_LIMIT) * np.sign(theta)
    return np.clip(np.where(outward, pushback, u), -voltage_limit, voltage_limit)


def observation(x: np.ndarray) -> np.ndarray:
    """``[cos θ, sin θ, cos α, sin α, θ̇, α̇]`` (float32) of states (4,) or (B, 4)."""
    x = np.asarray(x, dtype=float)
    obs = np.stack(
        [
            np.cos(x[..., 0]),
            np.sin(x[..., 0]),
            np.cos(x[..., 1]),
            np.sin(x[..., 1]),
            x[..., 2],
            x[..., 3],
        ],
        axis=-1,
    )
    return obs.astype(np.float32)


def _start_swingup(rng: np.random.Generator, n: int) -> np.ndarray:
    # Hanging, each state component ~ N(0, 0.01) (standard deviation 0.01).
    return rng.normal(0.0, 0.01, size=(n, 4))


# The stabilize task starts within STABILIZE_START of upright (and of the arm's centre).
STABILIZE_START = np.pi / 24  # rad, 7.5°
# A rig may start a task's episode this much farther from upright than the task's own starts.
START_MARGIN = np.pi / 24  # rad, 7.5°: 15° in all for stabilize, below the 20° handover region
START_REGIONS = {"stabilize": STABILIZE_START + START_MARGIN}  # task -> most |α − π|, rad


def start_region(task: str) -> float | None:
    """The most |α − π| (rad) at which an episode of ``task`` may start on a rig that starts
    where it is (``--target hw``): the task's widest start plus ``START_MARGIN``. None: the task
    starts anywhere (swing-up starts hanging, and a swing-up controller copes with any start)."""
    return START_REGIONS.get(task)


def from_upright(alpha: float) -> float:
    """|α − π| wrapped to [0, π], rad."""
    return float(abs(alpha % (2 * np.pi) - np.pi))


def _start_stabilize(rng: np.random.Generator, n: int) -> np.ndarray:
    # Near upright, on either side: θ = ±U(π/48, π/24), α = π ± U(π/48, π/24), at rest.
    lo, hi = np.pi / 48, STABILIZE_START
    x = np.zeros((n, 4))
    x[:, 0] = rng.choice([-1.0, 1.0], size=n) * rng.uniform(lo, hi, size=n)
    x[:, 1] = np.pi + rng.choice([-1.0, 1.0], size=n) * rng.uniform(lo, hi, size=n)
    return x


def _furuta(name: str, description: str, start, env_id: str, experts: tuple[str, ...]) -> Task:
    return Task(
        name,
        description,
        start,
        horizon=HORIZON,
        rate_hz=CONTROL_RATE_HZ,
        env_id=env_id,
        kind="furuta",
        state_dim=4,
        obs_dim=6,
        act_dim=1,
        max_action=VOLTAGE_LIMIT,
        experts=experts,
        return_scale=1.0,
        observe=observation,
    )


TASKS: dict[str, Task] = {
    "swingup": _furuta(
        "swingup",
        "swing up from hanging and hold upright",
        _start_swingup,
        "ctrlbox/FurutaSwingUp-v0",
        ("energy+lqr",),
    ),
    "stabilize": _furuta(
        "stabilize",
        "hold upright from a small offset",
        _start_stabilize,
        "ctrlbox/FurutaStabilize-v0",
        ("lqr",),
    ),
    **GYM_TASKS,
}


def get_task(name: str | Task) -> Task:
    """The task called ``name`` (a :class:`Task` is returned as it is); an unknown name lists the
    valid ones."""
    if isinstance(name, Task):
        return name
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)}")
    return TASKS[name]
