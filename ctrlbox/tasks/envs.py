"""Gymnasium environments of the Furuta tasks (``ctrlbox/FurutaSwingUp-v0``, ``…Stabilize-v0``).

Importing this module registers both ids, so that ``gymnasium.make("ctrlbox/FurutaSwingUp-v0")``
works after it; ``gymnasium.make("ctrlbox.tasks.envs:ctrlbox/FurutaSwingUp-v0")`` imports it on the
fly. The task (start distribution, reward, termination box, observation) is
:mod:`ctrlbox.tasks.furuta`'s and what reaches the motor :mod:`ctrlbox.targets.safety`'s: the
environment's step calls their one-state forms.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import register, registry

from ctrlbox.model import FurutaModel, FurutaParams
from ctrlbox.targets.safety import motor_voltage
from ctrlbox.tasks import TASKS, get_task
from ctrlbox.tasks.furuta import observe, out_of_box, step_reward


# ---------------------------------------------------------------------- the environment
class FurutaEnv(gym.Env[np.ndarray, np.ndarray]):
    """
    ## Description

    A Furuta (rotary inverted) pendulum, e.g. a Quanser Qube-Servo 2: a DC motor turns a horizontal
    arm, at whose tip a pendulum swings freely in the plane normal to the arm. The agent commands
    the motor voltage at 250 Hz. In the ``swingup`` task the pendulum starts hanging and must be
    swung up and held upright; in ``stabilize`` it starts a few degrees from upright and must be
    held there. The plant is the CasADi model :class:`ctrlbox.FurutaModel` (back-EMF included,
    RK4 with 4 substeps per 4 ms step by default). As in the simulation of Siebenborn et al. (2022),
    a soft arm limit stands between agent and motor: when |θ| > 1 rad and the arm moves outward, the
    command is replaced by ``−10 V/rad · (|θ| − 1) · sign θ``; the result is clipped to
    ±``params.voltage_limit``.

    State convention: ``x = (θ, α, θ̇, α̇)``, arm angle, pendulum angle and their rates, with
    ``α = 0`` hanging down and upright at ``α = ±π``.

    ## Action Space

    The action is a `ndarray` with shape `(1,)`: the commanded motor voltage.

    | Num | Action        | Min  | Max | Unit |
    |-----|---------------|------|-----|------|
    | 0   | motor voltage | -5.0 | 5.0 | V    |

    The bounds are ±``params.voltage_limit`` (5 V by default). An action outside them is not an
    error: the motor receives it clipped, the reward is charged for the unclipped value.

    ## Observation Space

    The observation is a `ndarray` with shape `(6,)` and dtype `float32`:

    | Num | Observation        | Min  | Max | Unit  |
    |-----|--------------------|------|-----|-------|
    | 0   | cos θ (arm)        | -1.0 | 1.0 |       |
    | 1   | sin θ (arm)        | -1.0 | 1.0 |       |
    | 2   | cos α (pendulum)   | -1.0 | 1.0 |       |
    | 3   | sin α (pendulum)   | -1.0 | 1.0 |       |
    | 4   | θ̇, arm rate        | -Inf | Inf | rad/s |
    | 5   | α̇, pendulum rate   | -Inf | Inf | rad/s |

    Inside an episode |θ̇| ≤ 30 and |α̇| ≤ 40 (the termination box); the terminal observation may
    lie beyond, so the rates are declared unbounded (±float32 max, as CartPole does). The true
    state is in ``info["x"]``.

    ## Rewards

    On the state *before* the step and the *unclipped* action ``u``:

    *r = exp(−cost) · dt*, with
    *cost = (α mod 2π − π)² + 5e-3 α̇² + 0.1 θ² + 2e-2 θ̇² + 3e-3 u²* and *dt = 0.004 s*.

    So ``0 < r ≤ dt``, the maximum earned upright at rest with zero action, and an episode of 1500
    steps returns at most 6.0.

    ## Starting State

    - ``swingup``: hanging, each state component ~ N(0, 0.01²) (standard deviation 0.01).
    - ``stabilize``: θ = ±U(π/48, π/24), α = π ± U(π/48, π/24) (independent signs), at rest.

    ``reset(options={"state": x0})`` starts from a given state ``x0`` (4,) instead.

    ## Episode End

    - Termination: the state after a step leaves the box |θ| ≤ 2, |α| ≤ 4π, |θ̇| ≤ 30, |α̇| ≤ 40.
    - Truncation: after 1500 steps (6 s at 250 Hz). The environment truncates itself, so
      ``env.unwrapped`` keeps the horizon; ``gymnasium.make`` adds a ``TimeLimit`` of the same
      length.

    ## Arguments

    - ``task``: ``"swingup"`` (default) or ``"stabilize"``.
    - ``params``: :class:`ctrlbox.FurutaParams` of the rig (default: the paper's simulation values).
    - ``integrator``: ``"rk4"`` (default) or ``"euler"`` (the paper's semi-implicit Euler).
    - ``substeps``: RK4 substeps per 4 ms step (default 4).
    - ``render_mode``: ``None`` or ``"rgb_array"`` (a 256×256 oblique view of arm and pendulum).

    ```python
    >>> import gymnasium as gym
    >>> import ctrlbox.tasks.envs
    >>> env = gym.make("ctrlbox/FurutaSwingUp-v0")
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, info["x"].shape
    ((6,), (4,))

    ```

    `info` of `reset` and `step` holds ``x``, the true state (4,) after the call, and ``voltage``,
    the voltage that reached the motor in the step (0.0 after `reset`).

    ## Version History

    * v0: Initial version (reward, start distributions and termination of Siebenborn et al., 2022).
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 250}

    def __init__(
        self,
        task: str = "swingup",
        params: FurutaParams | None = None,
        integrator: str = "rk4",
        substeps: int = 4,
        render_mode: str | None = None,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"unknown render_mode {render_mode!r}; valid modes: None, "
                + ", ".join(self.metadata["render_modes"])
            )
        self.task = get_task(task)
        if self.task.kind != "furuta":
            furuta = [name for name, t in TASKS.items() if t.kind == "furuta"]
            raise ValueError(
                f"FurutaEnv runs the Furuta tasks ({', '.join(furuta)}), not {task!r}: that task's "
                f"environment is {self.task.env_id}"
            )
        self.model = FurutaModel(params, integrator=integrator, substeps=substeps)
        self.params = self.model.params
        self.dt = self.task.dt
        self.horizon = self.task.horizon
        self.voltage_limit = float(self.params.voltage_limit)
        self.render_mode = render_mode

        v = self.voltage_limit
        self.action_space = spaces.Box(-v, v, shape=(1,), dtype=np.float32)
        rate_max = np.finfo(np.float32).max
        high = np.array([1.0, 1.0, 1.0, 1.0, rate_max, rate_max], dtype=np.float32)
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)

        # The model's preallocated CasADi buffers: writing the arguments and calling the trigger
        # skips CasADi's ~35 µs argument conversion.
        self._fast = self.model._fast_step
        self._x = (0.0, 0.0, 0.0, 0.0)
        self._steps = 0

    @property
    def state(self) -> np.ndarray:
        """The true state ``(θ, α, θ̇, α̇)`` (a copy)."""
        return np.array(self._x)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if options is not None and options.get("state") is not None:
            x0 = np.asarray(options["state"], dtype=float)
            if x0.shape != (4,):
                raise ValueError(f"options['state'] must have shape (4,), got {x0.shape}")
        else:
            x0 = self.task.sample_start(self.np_random, 1)[0]
        self._x = tuple(float(v) for v in x0)
        self._steps = 0
        return observe(*self._x), {"x": np.array(self._x), "voltage": 0.0}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        try:
            u = float(action[0])
        except (TypeError, IndexError):  # a bare scalar
            u = float(action)
        theta, alpha, theta_dot, alpha_dot = self._x
        reward = step_reward(theta, alpha, theta_dot, alpha_dot, u, self.dt)
        voltage = motor_voltage(theta, theta_dot, u, self.voltage_limit)

        fast = self._fast
        x_in = fast.args[0]
        x_in[0] = theta
        x_in[1] = alpha
        x_in[2] = theta_dot
        x_in[3] = alpha_dot
        fast.args[1][0] = voltage
        fast.args[2][0] = self.dt  # set every call: the buffer is shared with model.step
        fast()
        x_next = fast.res[0]
        self._x = theta, alpha, theta_dot, alpha_dot = x_next.tolist()

        self._steps += 1
        terminated = out_of_box(theta, alpha, theta_dot, alpha_dot)
        truncated = self._steps >= self.horizon
        obs = observe(theta, alpha, theta_dot, alpha_dot)
        return obs, reward, terminated, truncated, {"x": x_next.copy(), "voltage": voltage}

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn(
                "render() called without a render mode; create the environment with "
                "render_mode='rgb_array'"
            )
            return None
        return render_rig(self._x, self.params)


# ---------------------------------------------------------------------- rendering
_FRAME = 256
_AZIMUTH, _ELEVATION = math.radians(-35.0), math.radians(25.0)


def render_rig(x: tuple[float, ...] | np.ndarray, params: FurutaParams) -> np.ndarray:
    """An oblique orthographic view (256×256×3, uint8) of motor, arm and pendulum at state ``x``.

    The pendulum hangs along −z at ``α = 0`` and swings in the plane normal to the arm, in the
    direction of increasing ``θ`` for small positive ``α`` (the sign of the model's coupling term).
    """
    theta, alpha = float(x[0]), float(x[1])
    radial = np.array([math.cos(theta), math.sin(theta), 0.0])
    tangent = np.array([-math.sin(theta), math.cos(theta), 0.0])
    tip = params.Lr * radial
    end = tip + params.Lp * (math.sin(alpha) * tangent - math.cos(alpha) * np.array([0, 0, 1.0]))
    # Screen axes: e_u to the right, e_v up (with farther points drawn higher, seen from above).
    e_u = np.array([math.cos(_AZIMUTH), math.sin(_AZIMUTH), 0.0])
    e_v = np.array(
        [
            -math.sin(_ELEVATION) * math.sin(_AZIMUTH),
            math.sin(_ELEVATION) * math.cos(_AZIMUTH),
            math.cos(_ELEVATION),
        ]
    )
    scale = 0.45 * _FRAME / (params.Lr + params.Lp)

    def pixel(p: np.ndarray) -> np.ndarray:  # (column, row), image rows grow downwards
        return np.array([_FRAME / 2 + scale * (p @ e_u), _FRAME / 2 - scale * (p @ e_v)])

    rows, cols = np.mgrid[0:_FRAME, 0:_FRAME]
    image = np.full((_FRAME, _FRAME, 3), 255, dtype=np.uint8)
    base = np.array([0.0, 0.0, -0.6 * params.Lp])
    segments = [
        (base, np.zeros(3), 9.0, (60, 60, 60)),  # motor body
        (np.zeros(3), tip, 4.0, (90, 90, 200)),  # arm
        (tip, end, 3.0, (200, 40, 40)),  # pendulum
    ]
    for start, stop, width, color in segments:
        a, b = pixel(start), pixel(stop)
        ab = b - a
        t = ((cols - a[0]) * ab[0] + (rows - a[1]) * ab[1]) / max(float(ab @ ab), 1e-9)
        t = np.clip(t, 0.0, 1.0)
        dist2 = (cols - a[0] - t * ab[0]) ** 2 + (rows - a[1] - t * ab[1]) ** 2
        image[dist2 <= width**2] = color
    return image


# ---------------------------------------------------------------------- registration
ENV_IDS = {name: task.env_id for name, task in TASKS.items() if task.kind == "furuta"}
for _task, _env_id in ENV_IDS.items():
    if _env_id not in registry:  # re-importing must not warn about overriding
        register(
            id=_env_id,
            entry_point="ctrlbox.tasks.envs:FurutaEnv",
            max_episode_steps=get_task(_task).horizon,
            kwargs={"task": _task},
        )
