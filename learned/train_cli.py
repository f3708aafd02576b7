"""``ctrlbox train`` and ``ctrlbox export``: the learned room's training commands (plugins)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from ctrlbox.cli_output import fail


def train(
    model: Annotated[str, typer.Option(help="Model: dt, dlstm or bc.")],
    dataset: Annotated[str, typer.Option(help="Dataset id (see `ctrlbox datasets`).")],
    out: Annotated[Path, typer.Option(help="Checkpoint folder to write, e.g. runs/dlstm.")],
    epochs: Annotated[int, typer.Option(min=1, help="Epochs (an evaluation after each).")] = 2,
    steps_per_epoch: Annotated[int, typer.Option(min=1, help="Gradient steps per epoch.")] = 3000,
    seed: Annotated[int, typer.Option(help="Seed of weights and sampling.")] = 0,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "auto",
    compat: Annotated[
        str, typer.Option(help="paper (correct models) or release (the released code's defects).")
    ] = "paper",
    batch_size: Annotated[int, typer.Option(help="Batch size (0: the paper's, 64 / BC 128).")] = 0,
    lr: Annotated[float, typer.Option(help="AdamW learning rate.")] = 3e-5,
    warmup_steps: Annotated[
        int,
        typer.Option(
            help="Linear learning-rate warm-up, steps (the DT recipe's 10000). A budget shorter "
            "than the warm-up never reaches the full rate: for 6000 steps, 1000 is a good choice."
        ),
    ] = 10_000,
    eval_episodes: Annotated[int, typer.Option(help="Evaluation episodes per epoch.")] = 30,
    target_return: Annotated[
        float, typer.Option(help="Return to condition evaluations on (0: the dataset's best).")
    ] = 0.0,
    model_option: Annotated[
        list[str] | None,
        typer.Option("--model-option", help="Model config KEY=VALUE, e.g. timestep_init=0.02."),
    ] = None,
    resume: Annotated[bool, typer.Option(help="Continue the run in --out.")] = False,
) -> None:
    """Train a DT, DLSTM or BC policy offline on a dataset; checkpoint and evaluate each epoch.

    Example: ctrlbox train --model dlstm --dataset ctrlbox/stabilize/lqr-v0 --out runs/dlstm
    """
    from rich.console import Console

    from ctrlbox.cli_output import parse_kv, progress_bar
    from ctrlbox.learned.train import TrainConfig
    from ctrlbox.learned.train import train as run_training

    options: dict = {}
    for key, value in parse_kv(model_option, "--model-option").items():
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            options[key] = value
    if model not in ("dt", "dlstm", "bc"):
        fail(f"unknown model {model!r}; valid models: dt, dlstm, bc")
    if compat not in ("paper", "release"):
        fail(f"unknown compat {compat!r}; valid: paper, release")
    if out.exists() and not resume and any(out.iterdir()):
        fail(f"{out} exists: use --resume to continue it, or another --out")
    cfg = TrainConfig(
        model=model,
        dataset=dataset,
        out=str(out),
        epochs=epochs,
        steps_per_epoch=steps_per_epoch,
        batch_size=batch_size,
        lr=lr,
        warmup_steps=warmup_steps,
        seed=seed,
        device=device,
        compat=compat,
        eval_episodes=eval_episodes,
        target_return=target_return,
        model_options=options,
    )
    console = Console(stderr=True)
    budget = epochs * steps_per_epoch
    if warmup_steps > budget:
        console.print(
            f"[yellow]note:[/] the warm-up ({warmup_steps} steps) is longer than the budget "
            f"({budget}): the learning rate peaks at {budget / warmup_steps:.0%} of --lr "
            f"(try --warmup-steps {max(1, budget // 6)})"
        )

    def on_epoch(row: dict) -> None:
        console.print(
            f"epoch {row['epoch']}: step {row['step']}, loss {row['loss']:.5f}, "
            f"return {row['return_mean']:.3f} ± {row['return_std']:.3f} "
            f"({row['steps_per_second']:.0f} steps/s)"
        )

    try:
        with progress_bar("training", budget, fields={"loss": ".4f"}, transient=False) as bar:
            curve = run_training(
                cfg, resume=resume, on_step=lambda n, loss: bar(n, loss=loss), on_epoch=on_epoch
            )
    except (ValueError, FileNotFoundError) as exc:
        fail(str(exc))
    console.print(f"checkpoint: {out}; learning curve: {out / 'learning_curve.json'}")
    typer.echo(json.dumps(curve[-1] if curve else {}))


def export(
    checkpoint: Annotated[Path, typer.Option(help="Checkpoint folder from `ctrlbox train`.")],
    onnx: Annotated[Path, typer.Option(help="ONNX file to write.")],
) -> None:
    """Export a checkpoint's policy to ONNX, to run it through ONNX Runtime.

    Example: ctrlbox export --checkpoint runs/dlstm --onnx runs/dlstm/policy.onnx
    """
    from ctrlbox.learned.checkpoint import CheckpointError
    from ctrlbox.learned.export import export_onnx

    try:
        export_onnx(checkpoint, onnx)
    except (CheckpointError, ValueError, FileNotFoundError) as exc:
        fail(str(exc))
    typer.echo(f"wrote {onnx}")
