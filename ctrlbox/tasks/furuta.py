"""The Furuta tasks (``swingup``, ``stabilize``): their constants, start distributions, reward,
termination box and observation, each written once, in a batch form (the loop, datasets) and a
one-state form in floats (the gymnasium environments' step, where numpy's batch form costs
several µs for one state, more than the physics step; ``tests/core/test_envs.py`` checks that
both agree to the last bit).

Both tasks run 1500 steps at 250 Hz (6 s). The reward of a step is ``exp(−cost)·dt`` on the state
before the step and the controller's unclipped action, so an episode returns at most 6.0:

    cost = (α mod 2π − π)² + 5e-3 α̇² + 0.1 θ² + 2e-2 θ̇² + 3e-3 u²

An episode ends early when the state leaves the box |θ| ≤ 2, |α| ≤ 4π, |θ̇| ≤ 30, |α̇| ≤ 40.
What reaches the motor (the soft arm limit, the voltage clamp) is the targets' law
(:mod:`ctrlbox.targets.safety`), not the task's.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from ctrlbox.targets.safety import VOLTAGE_LIMIT
from ctrlbox.tasks.task import Task

CONTROL_RATE_HZ = 250.0
HORIZON = 1500
STATE_BOUNDS = np.array([2.0, 4 * np.pi, 30.0, 40.0])  # |θ|, |α|, |θ̇|, |α̇|
# The cost's weights: on (α mod 2π − π)², α̇², θ², θ̇², u².
W_ALPHA, W_ALPHA_DOT, W_THETA, W_THETA_DOT, W_U = 1.0, 5e-3, 0.1, 2e-2, 3e-3

_TWO_PI = 2.0 * math.pi
_THETA_MAX, _ALPHA_MAX, _THETA_DOT_MAX, _ALPHA_DOT_MAX = (float(b) for b in STATE_BOUNDS)


def _cost(theta, alpha, theta_dot, alpha_dot, u):
    """The step cost of floats or arrays (one expression, so both forms agree bit for bit)."""
    err_alpha = alpha % _TWO_PI - math.pi
    return (
        W_ALPHA * (err_alpha * err_alpha)
        + W_ALPHA_DOT * (alpha_dot * alpha_dot)
        + W_THETA * (theta * theta)
        + W_THETA_DOT * (theta_dot * theta_dot)
        + W_U * (u * u)
    )


def reward(x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """``exp(−cost)·dt`` for states ``x`` (B, 4) and unclipped actions ``u`` (B,)."""
    x = np.atleast_2d(x)
    u = np.asarray(u, dtype=float).reshape(-1)
    return np.exp(-_cost(x[:, 0], x[:, 1], x[:, 2], x[:, 3], u)) * dt


def step_reward(
    theta: float, alpha: float, theta_dot: float, alpha_dot: float, u: float, dt: float
) -> float:
    """:func:`reward` of one state and action, in floats."""
    return math.exp(-_cost(theta, alpha, theta_dot, alpha_dot, u)) * dt


def out_of_bounds(x: np.ndarray) -> np.ndarray:
    """True where a state (B, 4) has left the termination box (a NaN state has too)."""
    return ~np.all(np.abs(np.atleast_2d(x)) <= STATE_BOUNDS, axis=1)


def out_of_box(theta: float, alpha: float, theta_dot: float, alpha_dot: float) -> bool:
    """:func:`out_of_bounds` of one state, in floats."""
    # Written as "not inside" so that a NaN state counts as out of the box.
    return not (
        abs(theta) <= _THETA_MAX
        and abs(alpha) <= _ALPHA_MAX
        and abs(theta_dot) <= _THETA_DOT_MAX
        and abs(alpha_dot) <= _ALPHA_DOT_MAX
    )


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


def observe(theta: float, alpha: float, theta_dot: float, alpha_dot: float) -> np.ndarray:
    """:func:`observation` of one state, from floats."""
    return np.array(
        [math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha), theta_dot, alpha_dot],
        dtype=np.float32,
    )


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


def furuta_task(
    name: str,
    description: str,
    start: Callable[[np.random.Generator, int], np.ndarray],
    env_id: str = "",
    experts: tuple[str, ...] = (),
    random_return: float = 0.0,
) -> Task:
    """A task on the Furuta plant: its reward, box and observation, 1500 steps at 250 Hz, volts
    within the rig's limit; ``start`` draws its start states (``(rng, n) -> (n, 4)``)."""
    return Task(
        name=name,
        description=description,
        sample_start=start,
        horizon=HORIZON,
        rate_hz=CONTROL_RATE_HZ,
        env_id=env_id,
        kind="furuta",
        state_dim=4,
        obs_dim=6,
        act_dim=1,
        max_action=VOLTAGE_LIMIT,
        experts=experts,
        random_return=random_return,
        return_scale=1.0,
        observe=observation,
        reward=reward,
        terminated=out_of_bounds,
    )


FURUTA_TASKS: dict[str, Task] = {
    "swingup": furuta_task(
        "swingup",
        "swing up from hanging and hold upright",
        _start_swingup,
        "ctrlbox/FurutaSwingUp-v0",
        ("energy+lqr",),
        random_return=0.0022,  # ± 0.0031 over 100 episodes: random volts never swing it up
    ),
    "stabilize": furuta_task(
        "stabilize",
        "hold upright from a small offset",
        _start_stabilize,
        "ctrlbox/FurutaStabilize-v0",
        ("lqr",),
        random_return=0.357,  # ± 0.161 over 100 episodes: it falls out of the box in ~0.4 s
    ),
}
