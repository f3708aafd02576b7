"""What a task brings: its environment, what its controllers see, its policy's observation and
action, its experts, its horizon and its return scale.

Two kinds of task share the one :class:`Task` record:

- ``furuta`` (``swingup``, ``stabilize``): ctrlbox's own plant. The control loop
  (:mod:`ctrlbox.loop`) runs them on the ``sim`` and ``hw`` targets; a controller sees the state
  estimate ``(θ, α, θ̇, α̇)`` and commands volts; the policy's observation is
  ``[cos θ, sin θ, cos α, sin α, θ̇, α̇]``.
- ``gym`` (``pendulum``, ``inverted-pendulum``): a gymnasium environment, run as it is, batched
  through gymnasium's vector API by the same loop on the ``gymnasium`` target
  (:mod:`ctrlbox.targets.gym`); a controller sees the environment's observation and commands its
  action, and the policy's observation is that same observation. The environment is the plant:
  it rewards and ends its episodes itself.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

import ctrlbox.values as values

KINDS = ("furuta", "gym")


def episode_seed(seed: int | None, index: int) -> int:
    """The reset seed of episode ``index`` of a gym task's run seeded ``seed`` (None counts as
    0): an episode's start depends on neither the batch size nor the other episodes."""
    return int(np.random.SeedSequence([0 if seed is None else seed, index]).generate_state(1)[0])


@dataclass(frozen=True, kw_only=True)
class Task:
    """A task (see the module docstring for the two kinds); every field by keyword.

    name, description : how the command line names and describes it.
    sample_start : start distribution of a ``furuta`` task, ``(rng, n) -> (n, 4)`` states; None
        for a ``gym`` task, whose environment draws its own start from its reset seed.
    horizon : steps per episode; rate_hz : control steps per second.
    env_id : the gymnasium id of its environment (registered by ctrlbox for ``furuta`` tasks).
    kind : ``furuta`` or ``gym``.
    state_dim : size of what a controller sees each step (``furuta``: the state (4,); ``gym``: the
        environment's observation).
    obs_dim, act_dim : the learned policy's observation and action sizes.
    max_action : bound of the action (V or N·m); the learned heads are ``tanh × max_action``.
    observe : map from what a controller sees (B, state_dim) to the policy's observation
        (B, obs_dim), float32.
    reward, terminated : a ``furuta`` task's step reward ``(x (B, 4), u (B,), dt) -> (B,)`` and
        termination test ``x -> (B,) bool``, which the loop applies; None for a ``gym`` task,
        whose environment rewards and ends its episodes itself.
    experts : registered controllers (or ``A+B`` handovers) that solve the task, best first.
    return_scale : returns-to-go are divided by it before a return-conditioned model sees them.
    max_step_reward : the most one step can earn (None: ``dt``, the Furuta reward's bound).
    random_return : the mean return of the uniformly random policy on the task (``ctrlbox eval
        -c random --task NAME --episodes 100``, seed 0; the Furuta tasks on the paper's plant):
        the floor of :meth:`trajectory_quality`.
    obs_dtype : dtype of the environment's observations (what datasets store).
    """

    name: str
    description: str
    horizon: int
    rate_hz: float
    env_id: str
    kind: str
    state_dim: int
    obs_dim: int
    act_dim: int
    max_action: float
    observe: Callable[[np.ndarray], np.ndarray]
    sample_start: Callable[[np.random.Generator, int], np.ndarray] | None = None
    reward: Callable[[np.ndarray, np.ndarray, float], np.ndarray] | None = None
    terminated: Callable[[np.ndarray], np.ndarray] | None = None
    experts: tuple[str, ...] = ()
    return_scale: float = 1.0
    max_step_reward: float | None = None
    random_return: float = 0.0
    obs_dtype: str = "float32"

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown task kind {self.kind!r}; valid kinds: {', '.join(KINDS)}")
        if self.kind == "furuta" and None in (self.sample_start, self.reward, self.terminated):
            raise ValueError(
                f"furuta task {self.name!r} needs a start distribution, a reward and a "
                "termination test (ctrlbox.tasks.furuta.furuta_task gives the Furuta ones)"
            )

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def max_return(self) -> float:
        """The most an episode can return (``horizon × max_step_reward``)."""
        per_step = self.dt if self.max_step_reward is None else self.max_step_reward
        return self.horizon * per_step

    def trajectory_quality(self, mean_return: float) -> float:
        """TQ (Schweighofer et al. 2021), the quality of data whose episodes return
        ``mean_return`` on average: 0 at the random policy's return, 1 at the most an episode
        can return, ``(mean − random_return) / (max_return − random_return)``. With it the
        paper's own data returns give its dataset table's TQ (e.g. Furuta swing-up 2.93 → 0.49,
        Pendulum-v1 −207.53 → 0.83), which a ratio to the dataset's best episode cannot (a
        swing-up expert of 2.93 ± 0.63 would need an episode of 5.98)."""
        return float((mean_return - self.random_return) / (self.max_return - self.random_return))

    @property
    def is_gym(self) -> bool:
        return self.kind == "gym"

    def starts(self, seed: int | None, episodes: int) -> np.ndarray:
        """Where the episodes of a run seeded ``seed`` start: a ``furuta`` task's states
        (episodes, 4) from its start distribution; a ``gym`` task's reset seeds (episodes, 1),
        episode ``i``'s from :func:`episode_seed`, which its environment draws its start from."""
        if self.sample_start is not None:
            return self.sample_start(np.random.default_rng(seed), episodes)
        return np.array([[episode_seed(seed, i)] for i in range(episodes)], dtype=np.int64)

    def observation(self, x: np.ndarray) -> np.ndarray:
        """The policy's observation (B, obs_dim) or (obs_dim,), float32, of controller inputs."""
        return self.observe(x)

    def check_input(self, x: np.ndarray) -> np.ndarray:
        """``x`` as a (B, state_dim) float batch; another shape raises ValueError."""
        return values.as_rows(x, self.state_dim, f"task {self.name!r}: a controller input")
