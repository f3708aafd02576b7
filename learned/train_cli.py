"""``ctrlbox train`` and ``ctrlbox export``: the learned room's training commands (plugins).

``train``'s options are generated from :class:`ctrlbox.learned.train.TrainConfig`: each field is
an option with the field's default, so a field added there appears here by itself, with its
trailing comment as help unless :data:`HELP` says more. Each field's range or choices are
on the field (:mod:`ctrlbox.values`) and are checked, with every other check, before the first
training step.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import math
import os
import re
import shlex
import sys
import tempfile
import typing
from functools import cache
from pathlib import Path
from typing import Annotated, Any

import typer

import ctrlbox.values as values
from ctrlbox.console import duration, err_console, fail

# Help beyond a field's comment in TrainConfig (the comment is used for the others).
HELP = {
    "model": "Model (ctrlbox.learned.models): dt, dlstm or bc.",
    "dataset": "Dataset id (see `ctrlbox datasets`).",
    "out": "Checkpoint folder to write, e.g. runs/dlstm.",
    "epochs": "Epochs (a checkpoint and an evaluation after each).",
    "steps_per_epoch": "Gradient steps per epoch.",
    "batch_size": "Batch size (0: the paper's, 64 / BC 128).",
    "lr": "AdamW learning rate.",
    "weight_decay": "AdamW weight decay.",
    "warmup_steps": "Linear learning-rate warm-up, steps. The default is the DT recipe's 10000, "
    "made for the paper's 40 epochs: a budget shorter than the warm-up never reaches the full "
    "rate, so for the default 2 epochs (6000 steps) pass 1000, as README's runs and the grid's "
    "cpu budget do.",
    "grad_clip": "Gradient norm clipping.",
    "seed": "Seed of weights and sampling.",
    "device": "auto, cpu or cuda.",
    "compat": "paper (correct models) or release (the released code's defects).",
    "eval_episodes": "Evaluation episodes per epoch.",
    "target_return": "Return to condition evaluations on (0: the dataset's best).",
    "return_scale": "Returns-to-go are divided by this (0: the task's, Furuta 1, gym tasks 100).",
    "model_options": "Model config KEY=VALUE, e.g. timestep_init=0.02 (repeatable).",
}

# Off a terminal (a log), a progress line at most this often, and at each 10 % of the run.
PROGRESS_EVERY_S = 10.0


def _training_bar(steps: int, steps_per_epoch: int) -> Any:
    """The training progress bar of ``train`` (one cell or a pack): steps, loss, epoch, ETA."""
    from ctrlbox.console import progress_bar

    return progress_bar(
        "training",
        steps,
        fields={"loss": ".4f"},
        transient=False,
        every_s=PROGRESS_EVERY_S,
        rate="steps",
        part=("epoch", steps_per_epoch),
    )


@cache
def _field_comments() -> dict[str, str]:
    """The trailing comment of each TrainConfig field (possibly on a continuation line)."""
    from ctrlbox.learned.train import TrainConfig

    try:
        source = inspect.getsource(TrainConfig)
    except (OSError, TypeError):
        return {}
    comments: dict[str, str] = {}
    current = None
    for line in source.splitlines():
        field = re.match(r"\s{4}(\w+)\s*:", line)
        if field:
            current = field.group(1)
        if current and "#" in line:
            comments.setdefault(current, line.split("#", 1)[1].strip())
    return comments


def _help(name: str) -> str:
    return HELP.get(name) or _field_comments().get(name) or f"TrainConfig.{name}."


def _check(name: str, value: Any, flag: str) -> None:
    """``flag``'s value against its TrainConfig field's rule (ctrlbox.values)."""
    from ctrlbox.learned.train import TrainConfig

    try:
        values.check(value, flag, values.rule_of(TrainConfig, name))
    except KeyError:  # not a TrainConfig field
        return
    except values.BadValueError as exc:
        fail(str(exc))


def _flag(name: str) -> str:
    return "--model-option" if name == "model_options" else "--" + name.replace("_", "-")


def _parse_model_options(items: list[str] | None) -> dict[str, Any]:
    from ctrlbox.console import parse_kv

    options: dict[str, Any] = {}
    for key, value in parse_kv(items, "--model-option").items():
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            options[key] = value
        if isinstance(options[key], float) and not math.isfinite(options[key]):
            fail(f"--model-option {key} must be a finite number, got {value}")
    return options


def _parse_seeds(text: str) -> list[int]:
    """``--seeds 0,1,2``: distinct seeds in TrainConfig.seed's range, in the order given."""
    from ctrlbox.learned.train import TrainConfig

    rule = values.rule_of(TrainConfig, "seed")
    low, high = int(rule.low), int(rule.high)
    seeds: list[int] = []
    for item in text.split(","):
        item = item.strip()
        try:
            seed = int(item)
        except ValueError:
            fail(f"--seeds takes integers separated by commas (e.g. 0,1,2), got {item!r}")
        if not low <= seed <= high:
            fail(f"--seeds: each seed must be in [{low}, {high}], got {seed}")
        if seed in seeds:
            fail(f"--seeds names seed {seed} twice")
        seeds.append(seed)
    return seeds


def _check_model_options(kind: str, task: str, options: dict[str, Any]) -> None:
    """Build the model's config now, so that a wrong --model-option fails before any step."""
    from ctrlbox.learned.models import MODELS, make_config

    defaults = {f.name: f.default for f in dataclasses.fields(MODELS[kind][0])}
    for key, value in options.items():
        default = defaults.get(key)
        numeric = isinstance(default, int | float) and not isinstance(default, bool)
        hint = typing.get_type_hints(MODELS[kind][0]).get(key)
        if numeric and hint in (int, float):  # a plain number field (not "str | float")
            ok = isinstance(value, int | float) and not isinstance(value, bool)
            if not ok or not math.isfinite(value) or (hint is int and value != int(value)):
                fail(f"--model-option {key} must be a finite {hint.__name__}, got {value!r}")
    try:
        make_config(kind, task, **options)
    except (ValueError, TypeError) as exc:
        fail(f"--model-option: {exc}")


def _check_out(out: Path, resume: bool, cfg: Any, task: str) -> None:
    """Refuse an --out that training could not write or would spoil, before the first step."""
    from ctrlbox.learned.checkpoint import CheckpointError, checkpoint_info

    if out.exists() and not out.is_dir():
        fail(f"--out {out} is a file, not a checkpoint folder: choose another --out")
    if resume:
        try:
            info = checkpoint_info(out)
        except CheckpointError as exc:
            fail(f"--resume: {exc}")
        meta = info.get("meta", {})
        saved = {"--model": info.get("kind"), "--dataset": meta.get("dataset_id")}
        wanted = {"--model": cfg.model, "--dataset": cfg.dataset}
        differ = [flag for flag in saved if saved[flag] != wanted[flag]]
        if differ:
            have = " ".join(f"{flag} {saved[flag]}" for flag in differ)
            fail(
                f"--resume continues the run in {out}, which was trained with {have}: resume it "
                f"with those, or start a new run with another --out"
            )
        if meta.get("task") not in (None, task):
            fail(f"{out} holds a {meta.get('task')} model; the dataset is {task} data")
        return
    if out.exists() and any(out.iterdir()):
        fail(f"{out} exists: use --resume to continue it, or another --out")
    # Try the write now (a read-only or missing parent, a path under a file): not after an epoch.
    parent = out.parent if not out.exists() else out
    try:
        parent.mkdir(parents=True, exist_ok=True)
        probe = tempfile.mkdtemp(prefix=f".{out.name}.probe-", dir=parent)
        os.rmdir(probe)
    except OSError as exc:
        fail(f"cannot write the checkpoint folder {out}: {exc.strerror or exc}")


def _resume_hint(out: Path) -> str:
    """What an interrupted run saved, and how to continue it."""
    from ctrlbox.learned.checkpoint import CheckpointError, checkpoint_info

    try:
        step = checkpoint_info(out)["meta"].get("step", 0)
    except CheckpointError:
        return f"nothing was saved yet; {out} holds no checkpoint"
    argv = [a for a in sys.argv[1:] if a != "--resume"]
    again = shlex.join(["ctrlbox", *argv, "--resume"])
    return f"the checkpoint in {out} holds step {step} ({_saved_every()}); continue: {again}"


def _saved_every() -> str:
    """How often training saves, as the interrupted-run messages say it."""
    from ctrlbox.learned.train import checkpoint_every_s

    try:
        every = checkpoint_every_s()
    except ValueError:  # a wrong $CTRLBOX_CHECKPOINT_EVERY_S was refused at the start
        return "saved at each epoch's end"
    return f"saved at each epoch's end and every {duration(every)} of training"


def _train(**given: Any) -> None:
    from ctrlbox.learned.checkpoint import CheckpointError
    from ctrlbox.learned.datasets import DatasetError, dataset_info
    from ctrlbox.learned.models import MODELS
    from ctrlbox.learned.train import TrainConfig, resolve_device, resolve_precision
    from ctrlbox.learned.train import train as run_training

    resume = given.pop("resume")
    seeds_text = given.pop("seeds")
    seeds = None if seeds_text is None else _parse_seeds(seeds_text)
    given["model_options"] = _parse_model_options(given.pop("model_options"))
    if given["model"] not in MODELS:
        fail(f"unknown model {given['model']!r}; valid models: {', '.join(MODELS)}")
    for name, value in given.items():
        _check(name, value, _flag(name))
    out = Path(given["out"])
    given["out"] = str(out)
    cfg = TrainConfig(**given)
    try:
        device = resolve_device(cfg.device)
        task = dataset_info(cfg.dataset)["task"]
    except (DatasetError, ValueError) as exc:
        fail(str(exc))
    _, note = resolve_precision(cfg.precision, device)
    if note:  # bf16 (the default) on a CPU without AVX-512 bf16 or AMX
        err_console.print(f"[yellow]note:[/] {note}")
    _check_model_options(cfg.model, task, cfg.model_options)
    if seeds is not None:
        if cfg.seed != 0:
            fail("give --seed or --seeds, not both (--seeds 0,1,2 trains those seeds)")
        _train_seeds(cfg, seeds, resume, task, device)
        return
    _check_out(out, resume, cfg, task)

    budget = cfg.epochs * cfg.steps_per_epoch
    if cfg.warmup_steps > budget:
        err_console.print(
            f"[yellow]note:[/] the warm-up ({cfg.warmup_steps} steps) is longer than the budget "
            f"({budget}): the learning rate peaks at {budget / cfg.warmup_steps:.0%} of --lr "
            f"(try --warmup-steps {max(1, budget // 6)})"
        )

    def on_epoch(row: dict) -> None:
        err_console.print(
            f"epoch {row['epoch']}: step {row['step']}, loss {row['loss']:.5f}, "
            f"return {row['return_mean']:.3f} ± {row['return_std']:.3f} "
            f"({row['steps_per_second']:.0f} steps/s)"
        )

    def on_eval(epoch: int) -> None:
        err_console.print(
            f"epoch {epoch}: checkpoint written; evaluating {cfg.eval_episodes} episodes ..."
        )

    err_console.print(
        f"training {cfg.model} on {cfg.dataset}: {cfg.epochs} epochs of {cfg.steps_per_epoch} "
        f"steps on {device}; loading the dataset ...",
        highlight=False,
    )
    try:
        with _training_bar(budget, cfg.steps_per_epoch) as bar:
            curve = run_training(
                cfg,
                resume=resume,
                on_step=lambda n, loss: bar(n, loss=loss),
                on_epoch=on_epoch,
                on_eval=on_eval,
            )
    except KeyboardInterrupt:
        fail(f"interrupted: {_resume_hint(out)}", code=130)
    except (ValueError, FileNotFoundError, CheckpointError) as exc:  # a damaged --resume folder
        fail(str(exc))
    except OSError as exc:  # a full disk while saving: the last complete checkpoint stays
        fail(f"training stopped: {exc.strerror or exc}; {_resume_hint(out)}", code=1)
    err_console.print(f"checkpoint: {out}; learning curve: {out / 'learning_curve.json'}")
    typer.echo(json.dumps(curve[-1] if curve else {}))


def _train_seeds(cfg: Any, seeds: list[int], resume: bool, task: str, device: str) -> None:
    """``--seeds``: one cell a seed, OUT/sSEED, trained as one pack (ctrlbox.learned.pack)."""
    from ctrlbox.learned.checkpoint import CheckpointError
    from ctrlbox.learned.pack import PackError, train_pack

    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        fail(f"--out {out} is a file, not a folder for the seeds' checkpoints: choose another")
    if (out / "config.json").exists():
        fail(f"--out {out} is a checkpoint; --seeds writes one folder a seed in it: choose another")
    cfgs = [dataclasses.replace(cfg, seed=seed, out=str(out / f"s{seed}")) for seed in seeds]
    saved = [(Path(c.out) / "config.json").is_file() for c in cfgs]
    if resume and not any(saved):
        fail(f"--resume: no checkpoint in {out}/s{{{','.join(map(str, seeds))}}} to continue")
    for c, has in zip(cfgs, saved, strict=True):  # a seed with no epoch saved starts afresh
        _check_out(Path(c.out), resume and has, c, task)
    budget = cfg.epochs * cfg.steps_per_epoch
    if cfg.warmup_steps > budget:
        err_console.print(
            f"[yellow]note:[/] the warm-up ({cfg.warmup_steps} steps) is longer than the budget "
            f"({budget}): try --warmup-steps {max(1, budget // 6)}"
        )

    def on_epoch(i: int, row: dict) -> None:
        err_console.print(
            f"s{seeds[i]} epoch {row['epoch']}: step {row['step']}, loss {row['loss']:.5f}, "
            f"return {row['return_mean']:.3f} ± {row['return_std']:.3f} "
            f"({row['steps_per_second']:.1f} steps/s, pack of {row.get('pack_size', 1)})"
        )

    err_console.print(
        f"training {cfg.model} on {cfg.dataset}, seeds {', '.join(map(str, seeds))} as one "
        f"pack: {cfg.epochs} epochs of {cfg.steps_per_epoch} steps on {device}",
        highlight=False,
    )
    again = shlex.join(["ctrlbox", *[a for a in sys.argv[1:] if a != "--resume"], "--resume"])
    try:
        with _training_bar(budget, cfg.steps_per_epoch) as bar:
            curves = train_pack(
                cfgs,
                resume=resume,
                on_step=lambda n, losses: bar(n, loss=sum(losses) / len(losses)),
                on_epoch=on_epoch,
            )
    except KeyboardInterrupt:
        fail(f"interrupted: each seed's training is {_saved_every()}; continue: {again}", code=130)
    except (ValueError, FileNotFoundError, CheckpointError, PackError) as exc:
        fail(str(exc))
    except OSError as exc:
        fail(f"training stopped: {exc.strerror or exc}; continue: {again}", code=1)
    err_console.print(f"checkpoints: {', '.join(c.out for c in cfgs)}")
    last = [
        {"seed": c.seed, "out": c.out, **(curve[-1] if curve else {})}
        for c, curve in zip(cfgs, curves, strict=True)
    ]
    typer.echo(json.dumps(last))


def _build_train() -> Any:
    """The ``train`` command, its options generated from TrainConfig's fields."""
    from ctrlbox.learned.train import CHECKPOINT_EVERY_S, TrainConfig

    hints = typing.get_type_hints(TrainConfig)
    params, annotations = [], {}
    for f in dataclasses.fields(TrainConfig):
        kind = hints[f.name]
        if f.name == "model_options":
            kind, default = list[str] | None, None
        elif f.default is not dataclasses.MISSING:
            default = f.default
        else:
            default = inspect.Parameter.empty  # required
        if kind is str and f.name == "out":
            kind = Path
        option = typer.Option(_flag(f.name), help=_help(f.name))
        annotations[f.name] = Annotated[kind, option]
        params.append(
            inspect.Parameter(
                f.name,
                inspect.Parameter.KEYWORD_ONLY,
                default=default,
                annotation=annotations[f.name],
            )
        )
    seeds_option = typer.Option(
        "--seeds",
        help="Seeds to train as one pack (one process, one batched ensemble), e.g. 0,1,2: "
        "a checkpoint folder OUT/sSEED each, the same as --seed SEED alone would train.",
    )
    annotations["seeds"] = Annotated[str | None, seeds_option]
    params.append(
        inspect.Parameter(
            "seeds", inspect.Parameter.KEYWORD_ONLY, default=None, annotation=annotations["seeds"]
        )
    )
    resume_option = typer.Option("--resume", help="Continue the run in --out.")
    annotations["resume"] = Annotated[bool, resume_option]
    params.append(
        inspect.Parameter(
            "resume",
            inspect.Parameter.KEYWORD_ONLY,
            default=False,
            annotation=annotations["resume"],
        )
    )

    def train(**values: Any) -> None:
        _train(**values)

    train.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    train.__annotations__ = {**annotations, "return": None}
    train.__doc__ = """Train a DT, DLSTM or BC policy offline; checkpoint and evaluate each epoch.

    The training state is saved at each epoch's end and every {every} of training inside an
    epoch ($CTRLBOX_CHECKPOINT_EVERY_S sets it): --resume goes on from there as if never stopped.

    Every option is a field of TrainConfig with its default. Example, on the dataset that
    README's `ctrlbox collect --task stabilize --behavior lqr --action-noise 0.5 --episodes 200
    --name lqr-noisy` makes:

    \b
    ctrlbox train --model dlstm --dataset ctrlbox/stabilize/lqr-noisy-v0 \\
        --warmup-steps 1000 --out runs/dlstm
    """.replace("{every}", duration(CHECKPOINT_EVERY_S))
    return train


train = _build_train()


def export(
    checkpoint: Annotated[
        str,
        typer.Option(
            help="Checkpoint folder from `ctrlbox train`, or pretrained:NAME of a shipped policy."
        ),
    ],
    onnx: Annotated[Path, typer.Option("--onnx", "--out", help="ONNX file to write.")],
    force: Annotated[bool, typer.Option(help="Replace an existing --onnx file.")] = False,
) -> None:
    """Export a checkpoint's policy to ONNX, to run it through ONNX Runtime.

    A shipped policy is exported to a file of yours, never into the installed package; without
    -o onnx_path, `-o runtime=onnx` runs the export at ~/.cache/ctrlbox/onnx/NAME-SHA.onnx.
    Example: ctrlbox export --checkpoint runs/dlstm --onnx runs/dlstm/policy.onnx
    """
    from ctrlbox.learned.checkpoint import CheckpointError, checkpoint_info
    from ctrlbox.learned.export import ExportError, export_onnx
    from ctrlbox.learned.pretrained import (
        PREFIX,
        PretrainedError,
        inside_shipped_set,
        onnx_cache_path,
        resolve,
    )

    folder = Path(checkpoint)
    if checkpoint.startswith(PREFIX):
        try:
            folder = resolve(checkpoint)  # its files checked against the index's SHA-256
            sha = checkpoint_info(folder)["weights_sha256"]
        except (PretrainedError, CheckpointError) as exc:
            fail(str(exc))
        if inside_shipped_set(onnx):
            fail(
                f"--onnx {onnx} is inside the installed package's shipped policies: write it "
                "elsewhere; `-o runtime=onnx` looks for it at "
                f"{onnx_cache_path(checkpoint.removeprefix(PREFIX), sha)}"
            )
    if onnx.is_dir():
        fail(f"--onnx {onnx} is a folder: name the file to write, e.g. {onnx / 'policy.onnx'}")
    if onnx.suffix != ".onnx":
        fail(f"--onnx needs a .onnx path, got {onnx}")
    if onnx.exists() and not force:
        fail(f"{onnx} exists: pass --force to replace it, or choose another --onnx")
    try:
        checkpoint_info(folder)  # refuse a wrong folder before the slow export
        export_onnx(folder, onnx, progress=lambda text: err_console.print(f"export: {text}"))
    except (CheckpointError, ExportError, ValueError, FileNotFoundError) as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        fail(f"interrupted: nothing was written to {onnx}", code=130)
    except OSError as exc:  # the file is written under a temporary name: nothing half-written
        fail(f"cannot write {onnx}: {exc.strerror or exc}", code=1)
    typer.echo(f"wrote {onnx}")
