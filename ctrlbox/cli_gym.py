"""``ctrlbox run`` / ``ctrlbox eval`` on a gym task (``pendulum``, ``inverted-pendulum``).

A gym task has no plant model, target, sensor model or recording of its own: the gymnasium
environments are the plant, run batched through the vector API. So only the controller, its
options, the episodes, seed, batch size and duration apply; the Furuta-only options are refused.
The summary (and ``--json``) has the keys of every run, with target ``gymnasium``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import typer
from rich.console import Console

from ctrlbox.cli_output import err_console, fail, parse_kv, print_summary, progress_bar


def run_gym(
    task: str,
    controller: str,
    option: list[str] | None,
    checkpoint: Path | None,
    target_return: float | None,
    episodes: int,
    seed: int,
    batch_size: int,
    duration: float | None,
    json_out: bool,
    furuta_only: dict[str, Any],
) -> None:
    """Run ``controller`` on gym task ``task``; ``furuta_only`` maps each Furuta-only flag to
    whether it was given (those are refused)."""
    from ctrlbox.controllers.base import ControlContext, ControllerError
    from ctrlbox.registry import make_controller
    from ctrlbox.tasks import check_controller, get_task
    from ctrlbox.tasks.vector import run_vector

    given = [flag for flag, used in furuta_only.items() if used]
    if given:
        fail(
            f"{', '.join(given)}: Furuta-task options; task {task!r} runs the gymnasium "
            f"environment {get_task(task).env_id} (controller, -o, --checkpoint, --episodes, "
            "--seed, --batch-size, --duration apply)"
        )
    spec = get_task(task)
    options: dict = parse_kv(option, "--option")
    if checkpoint is not None:
        options["checkpoint"] = str(checkpoint)
    if target_return is not None:
        options["target_return"] = target_return
    try:
        check_controller(controller, spec)
        ctx = ControlContext(model=None, dt=spec.dt, task=spec.name)
        ctrl = make_controller(controller, ctx, **options)
    except (ControllerError, ValueError) as exc:
        fail(str(exc))
    horizon = round(duration / spec.dt) if duration is not None else None
    with progress_bar("episodes", episodes) as set_done:
        result = run_vector(
            ctrl,
            spec,
            episodes,
            seed,
            batch_size,
            horizon=horizon,
            on_episode=lambda i, _: set_done(i + 1),
            controller_name=controller,
        )
    summary = result.summary()
    print_summary(summary, err_console if json_out else Console())
    if json_out:
        sys.stdout.write(json.dumps(summary) + "\n")
        sys.stdout.flush()
    if result.stop_reason == "interrupted":
        raise typer.Exit(130)
