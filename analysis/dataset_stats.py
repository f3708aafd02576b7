"""What a dataset holds, measured once and written beside the results: size, returns, how widely
its states spread (state coverage), how predictable its commands are, and a few episodes' phase
portraits. ``ctrlbox grid datasets`` writes ``RESULTS/datasets/KEY.json`` for each dataset, so the
report never opens a dataset.

State coverage is measured two ways, both on the controller's state x = (θ, α, θ̇, α̇) with α
taken about upright for the Furuta tasks: the standard deviation of each component, and the
number of occupied cells of a fixed 4-D grid (``COVERAGE_BINS`` a side over ``COVERAGE_RANGE``),
which counts distinct regions visited whatever their shape.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ctrlbox.analysis.records import STATS_FORMAT
from ctrlbox.atomic import write_json

COVERAGE_BINS = 20
# half-widths of the grid for (θ, α about upright, θ̇, α̇) on the Furuta stabilize task
COVERAGE_RANGE = np.array([0.5, 0.5, 5.0, 10.0])
PHASE_EPISODES = 5
PHASE_STRIDE = 2


def dataset_stats(dataset_id: str, sha256: str) -> dict[str, Any]:
    """The statistics of dataset ``dataset_id`` (see the module docstring)."""
    from ctrlbox.learned.datasets import dataset_info, load_episodes

    info = dataset_info(dataset_id)
    episodes = load_episodes(dataset_id)
    states = np.concatenate([ep["states"][: len(ep["actions"])] for ep in episodes])
    actions = np.concatenate([ep["actions"] for ep in episodes]).reshape(-1)
    returns = np.array([float(np.sum(ep["rewards"])) for ep in episodes])
    furuta = info["task"] in ("swingup", "stabilize") and states.shape[1] == 4
    centred = states.copy()
    if furuta:  # α about upright, wrapped to (−π, π]
        centred[:, 1] = np.angle(np.exp(1j * (states[:, 1] - np.pi)))
    steps = [np.diff(np.asarray(ep["actions"]).reshape(-1)) for ep in episodes]
    rms = float(np.sqrt(np.mean(actions**2)))
    stats: dict[str, Any] = {
        "format": STATS_FORMAT,
        "id": dataset_id,
        "sha256": sha256,
        "task": info["task"],
        "behavior": info.get("behavior", ""),
        "quality": info.get("quality", ""),
        "action_noise": info.get("action_noise", 0.0),
        "action_labels": info.get("action_labels", "applied"),
        "episodes": len(episodes),
        "steps": len(actions),
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "return_max": float(returns.max()),
        "state_std": [float(v) for v in centred.std(axis=0)],
        "action_rms": rms,
        "action_abs_max": float(np.abs(actions).max()),
        "fraction_beyond_1V": float(np.mean(np.abs(actions) > 1.0)),
        # how much the command changes from one step to the next, against its size: low means
        # the previous action predicts the next (a model can copy it)
        "step_change_ratio": float(np.mean(np.abs(np.concatenate(steps))) / max(rms, 1e-12)),
    }
    if furuta:
        inside = np.all(np.abs(centred) < COVERAGE_RANGE, axis=1)
        cells = np.floor((centred[inside] / COVERAGE_RANGE + 1) / 2 * COVERAGE_BINS).astype(
            np.int64
        )
        stats["occupied_cells"] = len(np.unique(cells, axis=0))
        stats["fraction_in_grid"] = float(inside.mean())
        stats["coverage_grid"] = {
            "bins": COVERAGE_BINS,
            "half_widths": COVERAGE_RANGE.tolist(),
            "components": ["theta", "alpha - pi", "theta_dot", "alpha_dot"],
        }
        stats["phase"] = [
            {
                "alpha": np.round(ep["states"][::PHASE_STRIDE, 1], 4).tolist(),
                "alpha_dot": np.round(ep["states"][::PHASE_STRIDE, 3], 3).tolist(),
            }
            for ep in episodes[:PHASE_EPISODES]
        ]
    return stats


def write_dataset_stats(results: Path, key: str, dataset_id: str, sha256: str) -> Path:
    """Measure dataset ``dataset_id`` and write ``RESULTS/datasets/KEY.json``; return the path."""
    path = results / "datasets" / f"{key}.json"
    write_json(path, dataset_stats(dataset_id, sha256), indent=1)
    return path
