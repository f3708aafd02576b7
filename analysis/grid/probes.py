"""Probes of a trained cell, for the report's figures: phase portraits of a few evaluation
episodes, the return against the target return the policy is conditioned on, and (DLSTM on the
Furuta tasks) the return of the window mode against the streaming mode on the same episodes.

``ctrlbox grid probe`` runs them on finished cells whose checkpoint is still in the runs folder
(seed 0 by default) and writes ``RESULTS/BUDGET/probes/CELL.json``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from ctrlbox.analysis.records import PROBE_FORMAT, provenance
from ctrlbox.atomic import write_json

PHASE_EPISODES = 5
PHASE_STRIDE = 2
RTG_FRACTIONS = (0.25, 0.5, 0.75, 1.0, 1.25)  # target returns, as fractions of the data's best
RTG_EPISODES = 10
PROBE_SEED = 20_000  # start states apart from the training evaluations'
STREAMING_EPISODES = 30


def phase_episodes(checkpoint: Path, task: str, episodes: int = PHASE_EPISODES) -> list[dict]:
    """α and α̇ (every ``PHASE_STRIDE``-th step) of ``episodes`` simulated Furuta episodes."""
    from ctrlbox.controllers.base import ControlContext
    from ctrlbox.learned.checkpoint import checkpoint_info
    from ctrlbox.loop import LoopConfig, run
    from ctrlbox.model import FurutaModel
    from ctrlbox.registry import make_controller
    from ctrlbox.targets.sim import SimTarget
    from ctrlbox.tasks import get_task

    spec = get_task(task)
    plant = FurutaModel(backend="auto")
    ctx = ControlContext(model=plant, dt=spec.dt, task=spec.name)
    kind = checkpoint_info(checkpoint)["kind"]
    controller = make_controller(  # a DLSTM in the paper's window mode
        kind, ctx, checkpoint=str(checkpoint), threads=0, streaming=False
    )
    result = run(
        SimTarget(plant, spec.dt),
        controller,
        spec,
        LoopConfig(episodes=episodes, batch_size=episodes, seed=PROBE_SEED),
    )
    return [
        {
            "alpha": np.round(ep.states[::PHASE_STRIDE, 1], 4).tolist(),
            "alpha_dot": np.round(ep.states[::PHASE_STRIDE, 3], 3).tolist(),
            "return": ep.episode_return,
        }
        for ep in result.episodes
    ]


def rtg_sweep(checkpoint: Path, task: str, best_return: float) -> list[dict[str, float]]:
    """Mean and std of the return at target returns ``RTG_FRACTIONS`` × the data's best."""
    from ctrlbox.learned.train import evaluate_checkpoint

    points = []
    for fraction in RTG_FRACTIONS:
        target = fraction * best_return
        if target == 0:
            continue
        returns = evaluate_checkpoint(
            checkpoint,
            task,
            RTG_EPISODES,
            seed=PROBE_SEED,
            target_return=target,
            options={"streaming": False},  # a DLSTM in the paper's window mode
        )
        points.append(
            {
                "target_return": float(target),
                "mean": float(np.mean(returns)),
                "std": float(np.std(returns)),
            }
        )
    return points


def window_vs_streaming(checkpoint: Path, task: str, episodes: int = STREAMING_EPISODES) -> dict:
    """A DLSTM's returns in window mode (the paper's K-step window, the default) and in streaming
    mode (``streaming=true``: the LSTM state carried from step to step), on the same start
    states, with each evaluation's wall and CPU seconds (all episodes in one batch)."""
    from ctrlbox.learned.train import evaluate_checkpoint

    out: dict[str, Any] = {"episodes": episodes, "seed": PROBE_SEED}
    for mode, streaming in (("window", False), ("streaming", True)):
        wall, cpu = time.perf_counter(), time.process_time()
        returns = evaluate_checkpoint(
            checkpoint, task, episodes, seed=PROBE_SEED, options={"streaming": streaming}
        )
        out[mode] = {
            "returns": [round(float(r), 6) for r in returns],
            "mean": float(np.mean(returns)),
            "std": float(np.std(returns)),
            "wall_seconds": time.perf_counter() - wall,
            "cpu_seconds": time.process_time() - cpu,
        }
    return out


def probe_cell(result: dict[str, Any], checkpoint: Path, out: Path) -> dict[str, Any]:
    """Run the probes of one finished cell and write them to ``out``."""
    import torch

    from ctrlbox.learned.checkpoint import checkpoint_info

    torch.set_num_threads(1)
    cell = result["cell"]
    info = checkpoint_info(checkpoint)
    best = float(info.get("meta", {}).get("target_return", 0.0) or 0.0)

    probe: dict[str, Any] = {"format": PROBE_FORMAT, "cell": cell, "best_return": best}
    probe.update(provenance(checkpoint))
    if cell["task"] in ("swingup", "stabilize"):
        probe["phase"] = phase_episodes(checkpoint, cell["task"])
    if best:
        probe["rtg"] = rtg_sweep(checkpoint, cell["task"], best)
    if (  # the released DLSTM has no state to carry (its recurrence runs across the batch)
        cell["model"] == "dlstm"
        and cell["compat"] == "paper"
        and cell["task"] in ("swingup", "stabilize")
    ):
        probe["streaming"] = window_vs_streaming(checkpoint, cell["task"])
    write_json(out, probe, indent=None)
    return probe
