"""PPO (stable-baselines3) behaviour policies, as in Siebenborn et al. (2022).

``expert`` data are deterministic rollouts of the trained policy (through the core loop,
:class:`PolicyController`); ``replay`` data are every transition PPO saw while training, over all
its rollouts (:func:`train_ppo`).

The trained behaviour policy is saved without pickle: ``policy.safetensors`` (the torch state dict)
and ``policy.json`` (spaces, architecture, task, PPO settings); :func:`load_ppo_policy` rebuilds it.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import ctrlbox.values as values
from ctrlbox.console import progress_bar
from ctrlbox.learned.collect import control_context, rollout
from ctrlbox.results import EpisodeResult
from ctrlbox.tasks import Task, get_task

PROGRESS_EVERY_S = 10.0  # off a terminal, a line of PPO's progress at most this often


class PolicyController:
    """A stable-baselines3 policy as a ctrlbox controller: controller input → the task's
    observation → action (V, or the gym task's action).

    ``deterministic`` takes the mean action; actions are clipped to the action space, as SB3's
    ``predict`` (and its training loop) does before the environment sees them.
    """

    def __init__(
        self,
        policy: Any,
        deterministic: bool = True,
        name: str = "ppo",
        task: Task | str = "swingup",
    ) -> None:
        self.policy = policy
        self.deterministic = deterministic
        self.name = name
        self.task = get_task(task)

    def reset(self, batch_size: int = 1) -> None:
        pass

    def __call__(self, x: np.ndarray, reward: np.ndarray | None = None) -> np.ndarray:
        obs = self.task.observation(self.task.check_input(x))  # (B, obs_dim)
        actions, _ = self.policy.predict(obs, deterministic=self.deterministic)
        return np.asarray(actions, dtype=float).reshape(-1)


def collect_ppo_expert(
    policy: Any,
    task: str,
    episodes: int,
    seed: int = 0,
    batch_size: int = 50,
    show_progress: bool = True,
    params: Any = None,
) -> list[EpisodeResult]:
    """Deterministic rollouts of a trained PPO ``policy`` on ``task``, batched, on the plant of
    ``params`` (a Furuta task's FurutaParams; default the paper's rig)."""
    controller = PolicyController(policy, task=task)
    model = control_context(task, params).model
    return rollout(controller, task, episodes, seed, batch_size, show_progress, model=model)


# ---------------------------------------------------------------------- PPO
@dataclass(frozen=True)
class PPOConfig(values.Checked):
    """PPO settings: stable-baselines3's defaults (the paper publishes none), ``n_envs`` envs.

    The rollout per update is ``n_steps × n_envs`` transitions; a budget is rounded up to whole
    rollouts, so the replay dataset holds ``model.num_timesteps`` ≥ ``total_timesteps`` steps.
    """

    n_envs: int = values.field(4, 1, 1024)
    learning_rate: float = values.field(3e-4, 0.0, 1.0, low_open=True)
    n_steps: int = values.field(2048, 1, 10_000_000)
    batch_size: int = values.field(64, 1, 10_000_000)
    n_epochs: int = values.field(10, 1, 10_000)
    gamma: float = values.field(0.99, 0.0, 1.0)
    gae_lambda: float = values.field(0.95, 0.0, 1.0)
    clip_range: float = values.field(0.2, 0.0, 10.0, low_open=True)
    ent_coef: float = values.field(0.0, 0.0)
    vf_coef: float = values.field(0.5, 0.0)
    max_grad_norm: float = values.field(0.5, 0.0, low_open=True)
    net_arch: tuple[int, ...] = values.field((64, 64), 1, 65536)
    activation: str = values.field("tanh", choices=("tanh", "relu"))
    log_std_init: float = values.field(0.0, -20.0, 20.0)
    # PPO learns from reward × this; the data keep the true reward
    reward_scale: float = values.field(1.0, 0.0, low_open=True)
    # torch CPU threads; 0 leaves torch's setting (two spin against a busy core)
    threads: int = values.field(1, 0, 1024)
    use_sde: bool = False  # generalized state-dependent exploration (gSDE)
    # with use_sde: steps between noise matrices (-1: each rollout)
    sde_sample_freq: int = values.field(-1, -1)
    extra: dict[str, Any] = field(default_factory=dict)  # further PPO(...) keywords

    def __post_init__(self) -> None:
        super().__post_init__()
        # net_arch may arrive as floats from a command line ("64,64").
        object.__setattr__(self, "net_arch", tuple(int(n) for n in self.net_arch))


# Settings where stable-baselines3's defaults do not learn the task in a useful budget. Pendulum:
# RL Baselines3 Zoo's tuned PPO for Pendulum-v1 (gamma 0.9, lr 1e-3, gSDE), with rollouts of
# 1000 steps × 4 environments so that a budget of 20,000 steps is exactly 5 rollouts, i.e. the
# 100 training episodes of the paper's replay data (and mini-batches of 100 divide a rollout).
PPO_PRESETS: dict[str, dict[str, Any]] = {
    "pendulum": {
        "n_envs": 4,
        "n_steps": 1000,
        "batch_size": 100,
        "gamma": 0.9,
        "gae_lambda": 0.95,
        "n_epochs": 10,
        "ent_coef": 0.0,
        "learning_rate": 1e-3,
        "clip_range": 0.2,
        "use_sde": True,
        "sde_sample_freq": 4,
    },
}


def ppo_config_for(task: Task | str, options: dict[str, Any] | None = None) -> PPOConfig:
    """``task``'s PPO settings (:data:`PPO_PRESETS`, else SB3's defaults) with ``options`` over
    them: fields of :class:`PPOConfig`, as values or command-line strings. Unknown fields raise
    :class:`ctrlbox.controllers.ControllerError` listing the valid ones."""
    from ctrlbox.controllers.base import ControllerError

    options = dict(options or {})
    # converts strings, refuses unknown keys and values out of their fields' ranges
    parsed = values.parse(PPOConfig, options, "ppo", error=ControllerError)
    given = {key: getattr(parsed, key) for key in options}
    return PPOConfig(**{**PPO_PRESETS.get(get_task(task).name, {}), **given})


def _activation(name: str) -> Any:
    from torch import nn

    activations = {"tanh": nn.Tanh, "relu": nn.ReLU}
    if name not in activations:
        raise ValueError(f"unknown activation {name!r}; valid: {', '.join(activations)}")
    return activations[name]


def _reward_in_info(env: Any, scale: float = 1.0) -> Any:
    """Keep each step's true reward (float64) in ``info["reward"]`` (SB3's VecEnv keeps float32)
    and hand PPO ``reward × scale``."""
    import gymnasium as gym

    class RewardInInfo(gym.Wrapper):
        def step(self, action: Any) -> Any:
            obs, reward, terminated, truncated, info = self.env.step(action)
            info = {**info, "reward": float(reward)}
            return obs, reward * scale, terminated, truncated, info

    return RewardInInfo(env)


def _replay_recorder(spec: Task, set_done: Callable[[int], None]) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback

    horizon, gym_task = spec.horizon, spec.is_gym

    class ReplayRecorder(BaseCallback):
        """Every transition of every rollout, cut into episodes per environment.

        Actions are the clipped ones the environment received (its reward is charged on those);
        the Gaussian sample before clipping is kept as info ``sampled_action``. Each environment
        fills preallocated arrays of one episode (at most ``horizon`` steps). On a gym task the
        states are the observations, and there is no voltage.
        """

        def _on_training_start(self) -> None:
            n, H = self.training_env.num_envs, horizon
            self.t = np.zeros(n, dtype=int)
            self.obs = np.zeros((n, H + 1, spec.obs_dim), dtype=spec.obs_dtype)
            self.x = np.zeros((n, H + 1, spec.state_dim))
            self.u = np.zeros((n, H, spec.act_dim), dtype=np.float32)
            self.r = np.zeros((n, H))
            self.volt = np.zeros((n, H + 1, 1))
            self.sampled = np.zeros((n, H + 1, 1))
            self.episodes: list[dict[str, Any]] = []
            for i in range(n):
                self._start(i, self.model._last_obs[i])

        def _start(self, i: int, obs: np.ndarray) -> None:
            self.t[i] = 0
            self.obs[i, 0] = obs
            self.x[i, 0] = obs if gym_task else self.training_env.reset_infos[i]["x"]
            self.volt[i, 0] = 0.0
            self.sampled[i, 0] = np.nan

        def _on_step(self) -> bool:
            loc = self.locals
            for i, (done, info) in enumerate(zip(loc["dones"], loc["infos"], strict=True)):
                t = self.t[i]
                self.u[i, t] = loc["clipped_actions"][i]
                self.r[i, t] = info["reward"]
                self.sampled[i, t + 1] = loc["actions"][i]
                self.obs[i, t + 1] = info["terminal_observation"] if done else loc["new_obs"][i]
                if gym_task:
                    self.x[i, t + 1] = self.obs[i, t + 1]
                else:
                    self.x[i, t + 1] = info["x"]
                    self.volt[i, t + 1] = info["voltage"]
                self.t[i] = t + 1
                if done:
                    self._close(i, terminated=not info.get("TimeLimit.truncated", False))
                    self._start(i, loc["new_obs"][i])
            set_done(self.model.num_timesteps)
            return True

        def _on_training_end(self) -> None:
            for i in range(len(self.t)):  # cut off by the end of training: truncated
                if self.t[i]:
                    self._close(i, terminated=False, cut=True)

        def _close(self, i: int, terminated: bool, cut: bool = False) -> None:
            T = int(self.t[i])
            term = np.zeros(T, dtype=bool)
            trunc = np.zeros(T, dtype=bool)
            term[-1] = terminated
            trunc[-1] = cut or horizon <= T
            infos = {"sampled_action": self.sampled[i, : T + 1].copy()}
            if not gym_task:
                infos = {"voltage": self.volt[i, : T + 1].copy(), **infos}
            self.episodes.append(
                {
                    "observations": self.obs[i, : T + 1].copy(),
                    "actions": self.u[i, :T].copy(),
                    "rewards": self.r[i, :T].copy(),
                    "terminations": term,
                    "truncations": trunc,
                    "states": self.x[i, : T + 1].copy(),
                    "infos": infos,
                }
            )

    return ReplayRecorder()


def train_ppo(
    task: str,
    total_timesteps: int,
    seed: int,
    out_dir: Path | str,
    config: PPOConfig | None = None,
    show_progress: bool = True,
    params: Any = None,
) -> tuple[Any, list[dict[str, Any]]]:
    """Train PPO on ``task`` and save the policy in ``out_dir``; return it and the replay episodes.

    The replay episodes (dicts in the layout of :mod:`ctrlbox.learned.episodes`) hold every
    transition of training, ``model.num_timesteps`` of them. Without ``config``, the task's
    settings (:func:`ppo_config_for`). ``params``: a Furuta task's plant (FurutaParams; default the
    paper's rig), given to its environments.
    """
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import CallbackList
    from stable_baselines3.common.env_util import make_vec_env

    spec = get_task(task)
    cfg = config or ppo_config_for(spec)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    env = make_vec_env(
        spec.env_id,
        n_envs=cfg.n_envs,
        seed=seed,
        env_kwargs=None if params is None else {"params": params},
        wrapper_class=_reward_in_info,
        wrapper_kwargs={"scale": cfg.reward_scale},
    )
    model = PPO(
        "MlpPolicy",
        env,
        learning_rate=cfg.learning_rate,
        n_steps=cfg.n_steps,
        batch_size=cfg.batch_size,
        n_epochs=cfg.n_epochs,
        gamma=cfg.gamma,
        gae_lambda=cfg.gae_lambda,
        clip_range=cfg.clip_range,
        ent_coef=cfg.ent_coef,
        vf_coef=cfg.vf_coef,
        max_grad_norm=cfg.max_grad_norm,
        use_sde=cfg.use_sde,
        sde_sample_freq=cfg.sde_sample_freq,
        policy_kwargs={
            "net_arch": list(cfg.net_arch),
            "activation_fn": _activation(cfg.activation),
            "log_std_init": cfg.log_std_init,
        },
        seed=seed,
        device="cpu",
        verbose=0,
        **cfg.extra,
    )
    wall, cpu = time.perf_counter(), time.process_time()
    per_rollout = cfg.n_steps * cfg.n_envs
    planned = -(-total_timesteps // per_rollout) * per_rollout  # whole rollouts
    with progress_bar(
        "PPO timesteps", planned, show_progress, every_s=PROGRESS_EVERY_S, rate="steps"
    ) as set_done:
        recorder = _replay_recorder(spec, set_done)
        model.learn(total_timesteps=total_timesteps, callback=CallbackList([recorder]))
    env.close()
    info = {
        "task": spec.name,
        "env_id": spec.env_id,
        "seed": seed,
        "total_timesteps": total_timesteps,
        "timesteps_seen": int(model.num_timesteps),
        "train_wall_s": round(time.perf_counter() - wall, 1),
        "train_cpu_s": round(time.process_time() - cpu, 1),
        "torch_threads": torch.get_num_threads(),
        "ppo": asdict(cfg),
    }
    save_ppo_policy(model.policy, out_dir, info)
    return model.policy, recorder.episodes


# ---------------------------------------------------------------------- saving without pickle
POLICY_WEIGHTS = "policy.safetensors"
POLICY_CONFIG = "policy.json"


def _box(space: Any) -> dict[str, Any]:
    return {
        "low": space.low.tolist(),
        "high": space.high.tolist(),
        "shape": list(space.shape),
        "dtype": str(space.dtype),
    }


def save_ppo_policy(policy: Any, out_dir: Path | str, info: dict[str, Any]) -> Path:
    """Save an SB3 ``ActorCriticPolicy`` as safetensors weights plus a JSON description."""
    import stable_baselines3
    from safetensors.torch import save_file

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    weights = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    save_file(weights, str(out / POLICY_WEIGHTS))
    ppo = info.get("ppo", asdict(PPOConfig()))
    config = {
        "kind": "sb3-ppo-actor-critic",
        "observation_space": _box(policy.observation_space),
        "action_space": _box(policy.action_space),
        "net_arch": list(ppo["net_arch"]),
        "activation": ppo["activation"],
        "log_std_init": ppo["log_std_init"],
        "use_sde": bool(ppo.get("use_sde", False)),
        "stable_baselines3_version": stable_baselines3.__version__,
        **info,
    }
    (out / POLICY_CONFIG).write_text(json.dumps(config, indent=2))
    return out


def read_policy_info(path: Path | str) -> dict[str, Any]:
    """The JSON description of a saved behaviour policy."""
    file = Path(path) / POLICY_CONFIG
    if not file.is_file():
        raise FileNotFoundError(f"no saved PPO policy in {path} (missing {POLICY_CONFIG})")
    return json.loads(file.read_text())


def load_ppo_policy(path: Path | str) -> Any:
    """Rebuild a policy saved by :func:`save_ppo_policy` (eval mode, on the CPU)."""
    from gymnasium import spaces
    from safetensors.torch import load_file
    from stable_baselines3.common.policies import ActorCriticPolicy

    info = read_policy_info(path)

    def box(d: dict[str, Any]) -> spaces.Box:
        dtype = np.dtype(d["dtype"])
        return spaces.Box(np.array(d["low"], dtype), np.array(d["high"], dtype), dtype=dtype)

    policy = ActorCriticPolicy(
        box(info["observation_space"]),
        box(info["action_space"]),
        lr_schedule=lambda _: 0.0,
        net_arch=list(info["net_arch"]),
        activation_fn=_activation(info["activation"]),
        log_std_init=info["log_std_init"],
        use_sde=bool(info.get("use_sde", False)),
    )
    policy.load_state_dict(load_file(str(Path(path) / POLICY_WEIGHTS)), strict=True)
    policy.set_training_mode(False)
    return policy
