"""What a run returns: per-episode trajectories and timing, and the run's summary."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class EpisodeResult:
    """One episode, T control steps.

    Attributes
    ----------
    states : (T+1, 4) plant state before each step and after the last (true state in simulation,
        the filtered estimate on hardware).
    estimates : (T, 4) the state estimate the controller saw at each step.
    actions : (T,) the controller's command (V, before the arm limit and the clamp).
    applied : (T,) the voltage that reached the motor (V).
    rewards : (T,) reward of each step.
    modes : (T,) index into ``mode_names`` of the controller active at each step.
    mode_names : names of the modes (one entry for a plain controller).
    switches : (step, from_mode, to_mode) of every handover.
    terminated : the state left the termination box (or a safety stop on hardware).
    latency_us : (T,) compute time of each step, µs: estimate and act (from the sample's arrival
        on a paced target such as hw, where the filtering happens as the sample is read).
    period_us : (T,) wall time from the start of the previous step to this one, µs (the first
        entry is 0); in real time its spread around ``dt`` is the loop's jitter.
    dt : control period, s.
    measured : (T, 2) the angles the encoders read at each step (sim with a sensor model), rad;
        empty when the target has none.
    """

    states: np.ndarray
    estimates: np.ndarray
    actions: np.ndarray
    applied: np.ndarray
    rewards: np.ndarray
    modes: np.ndarray
    mode_names: tuple[str, ...]
    switches: list[tuple[int, str, str]] = field(default_factory=list)
    terminated: bool = False
    latency_us: np.ndarray = field(default_factory=lambda: np.zeros(0))
    period_us: np.ndarray = field(default_factory=lambda: np.zeros(0))
    dt: float = 1.0 / 250.0
    measured: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))

    @property
    def steps(self) -> int:
        return len(self.actions)

    @property
    def episode_return(self) -> float:
        return float(np.sum(self.rewards))

    @property
    def times(self) -> np.ndarray:
        """(T+1,) time of each entry of ``states``, s."""
        return np.arange(self.steps + 1) * self.dt


@dataclass
class RunResult:
    """A run of several episodes of one controller on one target."""

    controller: str
    task: str
    target: str
    episodes: list[EpisodeResult]
    seed: int | None = None
    deadline_misses: int = 0
    batch_size: int = 1
    stop_reason: str | None = None
    paced: bool = False
    target_stats: dict | None = None
    controller_stats: dict | None = None  # what the controllers counted (an MPC's solves, ...)

    @property
    def returns(self) -> np.ndarray:
        return np.array([e.episode_return for e in self.episodes])

    def latency_percentiles(self) -> dict[str, float]:
        """p50, p99 and max of the per-step compute latency over all episodes, µs."""
        return percentiles([e.latency_us for e in self.episodes])

    def jitter_percentiles(self) -> dict[str, float]:
        """p50, p99 and max of |step period − dt| over all episodes, µs (meaningful when paced)."""
        return percentiles(
            [np.abs(e.period_us[1:] - e.dt * 1e6) for e in self.episodes if len(e.period_us) > 1]
        )

    def summary(self) -> dict:
        """The run as a JSON-ready dict (the keys of ``ctrlbox run --json``)."""
        returns = self.returns
        return {
            "controller": self.controller,
            "task": self.task,
            "target": self.target,
            "episodes": len(self.episodes),
            "seed": self.seed,
            "returns": [round(float(r), 6) for r in returns],
            "return_mean": float(np.mean(returns)) if len(returns) else 0.0,
            "return_std": float(np.std(returns)) if len(returns) else 0.0,
            "steps": [e.steps for e in self.episodes],
            "terminated": [bool(e.terminated) for e in self.episodes],
            "switch_steps": [[int(s[0]) for s in e.switches] for e in self.episodes],
            "latency_us": self.latency_percentiles(),
            "deadline_misses": int(self.deadline_misses),
            "jitter_us": self.jitter_percentiles() if self.paced else None,
            "batch_size": self.batch_size,
            "stop_reason": self.stop_reason,
            "target_stats": self.target_stats,
            "controller_stats": self.controller_stats,
        }


def percentiles(series: list[np.ndarray]) -> dict[str, float]:
    """p50, p99 and max over the concatenated ``series`` (zeros when empty)."""
    values = np.concatenate(series) if series else np.zeros(0)
    if values.size == 0:
        return {"p50": 0.0, "p99": 0.0, "max": 0.0}
    return {
        "p50": float(np.percentile(values, 50)),
        "p99": float(np.percentile(values, 99)),
        "max": float(np.max(values)),
    }
