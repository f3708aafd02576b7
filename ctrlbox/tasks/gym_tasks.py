"""The paper's two gymnasium tasks, run on the environments themselves: ``pendulum`` and
``inverted-pendulum``.

Siebenborn et al. (2022) used four environments: the Furuta swing-up and stabilization (ctrlbox's
``swingup`` and ``stabilize``), gymnasium's ``Pendulum-v1`` (a swing-up) and MuJoCo's
``InvertedPendulum-v5`` (a stabilization). Nothing here copies or wraps those environments: a task
names its gymnasium id, and :mod:`ctrlbox.targets.gym` runs ``gymnasium.make_vec(id, n,
vectorization_mode="sync")`` with a controller. What a controller sees is the environment's
observation; what it returns is the environment's action (clipped to the action space before the
environment gets it, as stable-baselines3 clips); the reward, termination and horizon are the
environment's.

## pendulum: ``Pendulum-v1``

### Description

A rod of mass m = 1 kg and length l = 1 m hinged at one end in gravity g = 10 m/s², driven by a
torque at the hinge, integrated with semi-implicit Euler at dt = 0.05 s (20 Hz). The goal is to
swing it up and hold it upright. Angle θ = 0 is upright, positive counter-clockwise; the rate is
clipped to ±8 rad/s.

### Action Space

`ndarray` (1,): the torque, N·m, in [-2.0, 2.0] (``max_action`` 2.0).

### Observation Space (what a controller sees; the policy's observation too)

| Num | Observation | Min  | Max | Unit  |
|-----|-------------|------|-----|-------|
| 0   | cos θ       | -1.0 | 1.0 |       |
| 1   | sin θ       | -1.0 | 1.0 |       |
| 2   | θ̇           | -8.0 | 8.0 | rad/s |

### Rewards

*r = −(θ² + 0.1 θ̇² + 0.001 u²)*, θ wrapped to [−π, π), u the clipped torque: 0 at best,
−16.27 at worst, so an episode returns in [−3254, 0].

### Starting State

θ ~ U(−π, π), θ̇ ~ U(−1, 1), drawn by the environment from its reset seed.

### Episode End

Never terminates; truncated after 200 steps (10 s).

### Experts

``pendulum-energy``: energy swing-up with an LQR catch (:mod:`ctrlbox.controllers.pendulum`).

## inverted-pendulum: ``InvertedPendulum-v5``

### Description

MuJoCo's cart-pole: a cart on a rail (|x| ≤ 1 m) carries a hinged pole, and a motor pushes the
cart (gear 100). MuJoCo steps at 0.02 s with RK4, two steps per action (dt = 0.04 s, 25 Hz). The
goal is to keep the pole upright.

### Action Space

`ndarray` (1,): the motor's control, in [-3.0, 3.0] (``max_action`` 3.0).

### Observation Space (what a controller sees; the policy's observation too)

| Num | Observation     | Unit  |
|-----|-----------------|-------|
| 0   | cart position x | m     |
| 1   | pole angle φ    | rad   |
| 2   | cart velocity ẋ | m/s   |
| 3   | pole rate φ̇     | rad/s |

float64, unbounded (MuJoCo's ``qpos`` and ``qvel``).

### Rewards

1 for every step whose result is not terminal, so an episode returns its length: 1000 at best.

### Starting State

``qpos`` and ``qvel`` all U(−0.01, 0.01), drawn by the environment from its reset seed.

### Episode End

Terminated when |φ| > 0.2 rad (or the state is not finite); truncated after 1000 steps (40 s).

### Experts

``invpend-lqr``: a discrete-time LQR on MuJoCo's linearization
(:mod:`ctrlbox.controllers.invpend`).

## Version History

* v0: the two tasks, on gymnasium 1.4's ``Pendulum-v1`` and ``InvertedPendulum-v5``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ctrlbox.tasks.task import Task


def _as_observation(x: np.ndarray) -> np.ndarray:
    # What the controller sees is the environment's observation: the map is the identity.
    return np.asarray(x, dtype=np.float32)


PENDULUM = Task(
    name="pendulum",
    description="gymnasium Pendulum-v1: swing up and hold a torque-limited pendulum",
    horizon=200,
    rate_hz=20.0,  # dt = 0.05 s
    env_id="Pendulum-v1",
    kind="gym",
    state_dim=3,
    obs_dim=3,
    act_dim=1,
    max_action=2.0,
    experts=("pendulum-energy",),
    # Returns lie in about [-1600, -100] for sensible policies: /100 brings the returns-to-go a
    # return-conditioned model reads to O(1..10), as the Furuta returns (≤ 6) are.
    return_scale=100.0,
    max_step_reward=0.0,
    random_return=-1204.1,  # ± 291.5 over 100 episodes (gymnasium's own sampler: -1207.6)
    obs_dtype="float32",
    observe=_as_observation,
)

INVERTED_PENDULUM = Task(
    name="inverted-pendulum",
    description="MuJoCo InvertedPendulum-v5: keep a pole upright on a cart",
    horizon=1000,
    rate_hz=25.0,  # dt = 0.04 s: 2 MuJoCo steps of 0.02 s
    env_id="InvertedPendulum-v5",
    kind="gym",
    state_dim=4,
    obs_dim=4,
    act_dim=1,
    max_action=3.0,
    experts=("invpend-lqr",),
    return_scale=100.0,  # returns in [1, 1000]
    max_step_reward=1.0,
    random_return=5.17,  # ± 3.11 over 100 episodes: the pole falls within a few steps
    obs_dtype="float64",
    observe=_as_observation,
)

GYM_TASKS: dict[str, Task] = {t.name: t for t in (PENDULUM, INVERTED_PENDULUM)}


def make_env(task: Task, **kwargs: Any) -> Any:
    """One environment of a gym task (``gymnasium.make`` of its id, with gymnasium's wrappers)."""
    import gymnasium as gym

    return gym.make(task.env_id, **kwargs)


def make_vec_env(task: Task, num_envs: int) -> Any:
    """``num_envs`` environments of a gym task behind gymnasium's synchronous vector API.

    Synchronous: the environments step in this process one after another (their steps take
    microseconds; subprocesses would cost more than they save on two cores).
    """
    import gymnasium as gym

    return gym.make_vec(task.env_id, num_envs=num_envs, vectorization_mode="sync")
