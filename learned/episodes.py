"""One dataset episode: its arrays, their validation, and the trajectory-quality measure.

One episode of T steps, as stored (and as :func:`ctrlbox.learned.datasets.load_episodes`
returns it):

| key | shape, dtype | meaning |
|---|---|---|
| observations | (T+1, 6) float32 | ``[cos θ, sin θ, cos α, sin α, θ̇, α̇]`` before each step, after |
| actions | (T, 1) float32 | the command the environment got (V, before arm limit and clamp) (*) |
| rewards | (T,) float64 | reward of each step |
| terminations | (T,) bool | the state left the termination box (last step only) |
| truncations | (T,) bool | the episode reached the horizon, or was cut off (last step only) |
| states | (T+1, 4) float64 | true state ``(θ, α, θ̇, α̇)``, stored as Minari info ``x`` |
| infos | dict of (T+1, ...) | further per-step infos, e.g. ``voltage`` (T+1, 1) |

(*) In a dataset collected with ``--action-labels intended``, the expert's command before the
noise instead (its metadata records ``action_labels``); ``infos["voltage"]`` is still what the
plant got.

That is the Furuta tasks' layout. A gym task's episodes (``pendulum``, ``inverted-pendulum``) hold
the environment's observations (T+1, obs_dim) in its dtype (float32 for Pendulum-v1, float64 for
InvertedPendulum-v5), the actions it got (clipped to its action space), and as ``states`` the same
observations in float64 (what the controller saw); they have no ``voltage`` info.

Infos follow the environment's convention: entry 0 belongs to the reset, entry t+1 to step t (so
``infos["voltage"][0]`` is 0). Minari 0.5.4's arrow reader cannot decode 1-D info arrays, so every
info is stored at least 2-D.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ctrlbox.results import EpisodeResult
from ctrlbox.tasks import Task, get_task


class DatasetError(ValueError):
    """A dataset could not be written or read (wrong id, shapes, or a corrupt folder)."""


def episode_from_result(
    result: EpisodeResult, horizon: int, task: Task | str = "swingup"
) -> dict[str, Any]:
    """A dataset episode of ``task`` from a run's :class:`EpisodeResult` (``horizon`` in steps)."""
    spec = get_task(task)
    T = result.steps
    truncations = np.zeros(T, dtype=bool)
    terminations = np.zeros(T, dtype=bool)
    if T:
        terminations[-1] = result.terminated
        truncations[-1] = horizon <= T
    states = np.asarray(result.states, dtype=np.float64)
    if spec.is_gym:  # the states are the environment's observations
        observations, infos = states.astype(spec.obs_dtype), {}
    else:
        voltage = np.zeros((T + 1, 1))
        voltage[1:, 0] = result.applied
        observations, infos = spec.observation(states), {"voltage": voltage}
    return {
        "observations": observations,
        "actions": np.asarray(result.actions, dtype=np.float32).reshape(T, spec.act_dim),
        "rewards": np.asarray(result.rewards, dtype=np.float64),
        "terminations": terminations,
        "truncations": truncations,
        "states": states,
        "infos": infos,
    }


def _arrays(spec: Task) -> dict[str, tuple[int, tuple[int, ...], Any]]:
    """Per-episode arrays of ``spec``'s episodes: (rows beyond T, shape of a row, dtype)."""
    return {
        "observations": (1, (spec.obs_dim,), np.dtype(spec.obs_dtype)),
        "actions": (0, (spec.act_dim,), np.float32),
        "rewards": (0, (), np.float64),
        "terminations": (0, (), bool),
        "truncations": (0, (), bool),
        "states": (1, (spec.state_dim,), np.float64),
    }


def check_episode(
    index: int, ep: Mapping[str, Any] | EpisodeResult, horizon: int, task: Task | str = "swingup"
) -> dict[str, Any]:
    """Episode ``index`` of ``task`` as stored: arrays of the right shapes and dtypes (a loop
    result converted first); raises :class:`DatasetError` with what is wrong."""
    spec = get_task(task)
    if isinstance(ep, EpisodeResult):
        ep = episode_from_result(ep, horizon, spec)
    arrays = _arrays(spec)
    missing = sorted(set(arrays) - set(ep))
    if missing:
        raise DatasetError(f"episode {index} lacks {', '.join(missing)}")
    T = len(ep["rewards"])
    if T < 1:
        raise DatasetError(f"episode {index} has no steps")
    out: dict[str, Any] = {"infos": {}}
    for key, (extra, row, dtype) in arrays.items():
        value = np.asarray(ep[key], dtype=dtype)
        if key == "actions" and value.shape == (T,):
            value = value.reshape(T, 1)
        if value.shape != (T + extra, *row):
            raise DatasetError(
                f"episode {index}: {key} must have shape {(T + extra, *row)}, got {value.shape}"
            )
        out[key] = value
    for key, value in dict(ep.get("infos") or {}).items():
        value = np.asarray(value)
        if key == "x" or value.shape[:1] != (T + 1,):
            raise DatasetError(
                f"episode {index}: info {key!r} must have T+1 = {T + 1} rows (and x is taken by "
                f"the states), got shape {value.shape}"
            )
        out["infos"][key] = value.reshape(T + 1, -1) if value.ndim == 1 else value
    return out


def trajectory_quality(returns: Sequence[float] | np.ndarray, task: Task | str) -> float:
    """TQ of episodes of ``task`` that returned ``returns`` (:meth:`Task.trajectory_quality`
    of their mean; NaN without episodes)."""
    returns = np.asarray(returns, dtype=float)
    if returns.size == 0:
        return float("nan")
    return get_task(task).trajectory_quality(float(np.mean(returns)))
