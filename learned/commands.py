"""The ``ctrlbox collect`` and ``ctrlbox datasets`` commands (entry points ``ctrlbox.commands``).

Both are plain Typer command functions; the core CLI registers them by name, and imports this
module only when one of them runs.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import sys
import tempfile
import textwrap
import time
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any, NoReturn

import typer

from ctrlbox.console import JsonSummary, TaskName, check_number, fail, make_console
from ctrlbox.learned.choices import QUALITIES, default_quality
from ctrlbox.model.params import PARAMS_HELP

Quality = StrEnum("Quality", {q: q for q in QUALITIES})


class ActionLabels(StrEnum):
    applied = "applied"
    intended = "intended"


def _check_behavior(behavior: str) -> None:
    from ctrlbox.registry import available_controllers

    names = available_controllers()
    parts = behavior.split("+")
    if behavior == "ppo" or (len(parts) <= 2 and all(p in names for p in parts)):
        return
    fail(
        f"unknown behaviour {behavior!r}; valid behaviours: ppo, a registered controller "
        f"({', '.join(names)}), or a handover pair A+B such as energy+lqr"
    )


def collect(
    name: Annotated[
        str,
        typer.Option(
            help="Dataset name: stored as ctrlbox/<task>/<name>-v0 (or a full Minari id)."
        ),
    ],
    behavior: Annotated[
        str,
        typer.Option(help="Behaviour policy: ppo, a registered controller, or a pair A+B."),
    ],
    task: Annotated[TaskName, typer.Option(help="Task the data are collected on.")] = (
        TaskName.swingup
    ),
    quality: Annotated[
        Quality | None,
        typer.Option(
            help="expert: rollouts of the behaviour; replay: all of PPO's training data; "
            "random: the random policy's rollouts. Default: random for --behavior random, "
            "expert otherwise."
        ),
    ] = None,
    episodes: Annotated[
        int | None, typer.Option(min=1, help="Episodes to collect (expert data; default 200).")
    ] = None,
    action_noise: Annotated[
        float, typer.Option(min=0.0, help="Std of Gaussian noise on the command, V (classical).")
    ] = 0.0,
    action_labels: Annotated[
        ActionLabels,
        typer.Option(
            help="With --action-noise, the actions recorded: the noisy command the plant got "
            "(applied) or the expert's before the noise (intended, as in DART)."
        ),
    ] = ActionLabels.applied,
    seed: Annotated[int, typer.Option(help="Seed of start states, noise and PPO.")] = 0,
    ppo_timesteps: Annotated[
        int, typer.Option(min=1, help="PPO training budget, environment steps.")
    ] = 200_000,
    ppo_envs: Annotated[int, typer.Option(min=1, help="Parallel environments of PPO.")] = 4,
    ppo_option: Annotated[
        list[str] | None,
        typer.Option(
            help="PPO setting KEY=VALUE (repeatable), a field of PPOConfig: gamma, gae_lambda, "
            "batch_size, n_steps, learning_rate, reward_scale, net_arch=64,64, ..."
        ),
    ] = None,
    ppo_policy: Annotated[
        str | None,
        typer.Option(
            help="Expert data from a saved PPO policy instead of training one: its folder, or the "
            "id of a PPO dataset that holds it."
        ),
    ] = None,
    batch_size: Annotated[int, typer.Option(min=1, help="Episodes simulated in parallel.")] = 50,
    params: Annotated[str, typer.Option(help=PARAMS_HELP + " Furuta tasks only.")] = "paper",
    overwrite: Annotated[bool, typer.Option(help="Replace a dataset with the same id.")] = False,
    json_out: JsonSummary = False,
) -> None:
    """Collect an offline dataset (Minari format) from a classical expert or PPO.

    Example: ctrlbox collect --task swingup --behavior energy+lqr --episodes 200 --name energy-lqr
    """
    from ctrlbox.learned import collect as col
    from ctrlbox.learned import ppo as ppo_mod
    from ctrlbox.learned.datasets import (
        DatasetError,
        dataset_id_for,
        dataset_info,
        dataset_root,
        write_dataset,
    )

    _check_behavior(behavior)
    check_number(action_noise, "--action-noise", 0.0, 100.0)
    try:
        dataset_id = dataset_id_for(task.value, name)
    except DatasetError as exc:
        fail(str(exc))
    if (dataset_root() / dataset_id).exists() and not overwrite:
        fail(f"dataset {dataset_id} exists already; pick another --name or pass --overwrite")
    ppo = behavior == "ppo"
    if quality is None:
        quality = Quality(default_quality(behavior))
    if (quality is Quality.random) != (behavior == "random"):
        fail("--quality random goes with --behavior random, and only with it")
    if quality is Quality.replay and not ppo:
        fail("replay data are PPO's training transitions: use --behavior ppo")
    if quality is Quality.replay and (episodes is not None or ppo_policy is not None):
        fail("--quality replay holds every training transition; size it with --ppo-timesteps")
    if ppo_policy is not None and not ppo:
        fail("--ppo-policy needs --behavior ppo")
    if action_noise and ppo:
        fail("--action-noise applies to classical behaviours")
    if action_labels is ActionLabels.intended and not action_noise:
        fail("--action-labels intended records the command before the noise: add --action-noise")
    if ppo_option and not ppo:
        fail("--ppo-option needs --behavior ppo")
    ppo_config = _ppo_config(task.value, ppo_envs, ppo_option)
    plant = _plant(task.value, params)
    n_episodes = episodes or 200
    out = make_console(stderr=json_out)
    extra: dict[str, Any] = {"seed": seed}
    if plant is not None:  # what the data were collected on, read back by `ctrlbox datasets`
        extra["params_source"] = Path(params).name if params.endswith(".toml") else params
        extra["params"] = dataclasses.asdict(plant)
    attachments: dict[str, Path] = {}
    cpu0, wall0 = time.process_time(), time.perf_counter()
    # Ctrl-C: the dataset is written atomically at the very end, so nothing of it exists yet.
    # The control loop catches the interrupt itself and the collector turns that into an error:
    # a handler records that Ctrl-C came, whichever of the two reaches us.
    interrupted: list[int] = []

    def on_interrupt(signum: int, frame: object) -> None:
        interrupted.append(signum)
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, on_interrupt)
    try:
        with tempfile.TemporaryDirectory(prefix="ctrlbox-ppo-") as tmp:
            if not ppo:
                extra["action_noise"] = action_noise
                extra["action_labels"] = action_labels.value
                try:
                    data: list = col.collect_classical(
                        task.value,
                        behavior,
                        n_episodes,
                        seed,
                        action_noise,
                        batch_size,
                        action_labels=action_labels.value,
                        params=plant,
                    )
                except ValueError as exc:  # ControllerError: e.g. a learned controller's options
                    fail(f"cannot build behaviour {behavior!r}: {exc}")
            else:
                policy_dir = Path(tmp) / "behavior_policy"
                if ppo_policy is None:
                    out.print(f"training PPO on {task.value} for {ppo_timesteps} steps ...")
                    policy, replay = ppo_mod.train_ppo(
                        task.value, ppo_timesteps, seed, policy_dir, ppo_config, params=plant
                    )
                else:
                    policy_dir = _saved_policy(ppo_policy)
                    policy, replay = ppo_mod.load_ppo_policy(policy_dir), []
                info = ppo_mod.read_policy_info(policy_dir)
                if info["task"] != task.value:
                    out.print(f"[yellow]note:[/] the policy was trained on {info['task']}")
                extra["behavior_policy"] = info
                attachments["behavior_policy"] = policy_dir
                if quality is Quality.replay:
                    data = replay
                else:
                    data = ppo_mod.collect_ppo_expert(
                        policy, task.value, n_episodes, seed, batch_size, params=plant
                    )
            extra["collect_cpu_s"] = round(time.process_time() - cpu0, 1)
            extra["collect_wall_s"] = round(time.perf_counter() - wall0, 1)
            out.print(f"writing {len(data)} episodes to {dataset_id} ...", highlight=False)
            try:
                path = write_dataset(
                    dataset_id,
                    data,
                    task.value,
                    behavior,
                    quality.value,
                    extra,
                    overwrite=overwrite,
                    attachments=attachments,
                    show_progress=True,
                )
            except DatasetError as exc:
                fail(str(exc))
    except (KeyboardInterrupt, RuntimeError):
        if not interrupted:
            raise
        _exit_now(130, f"interrupted: nothing was written ({dataset_id} was not created)")
    meta = dataset_info(dataset_id)
    summary = {"id": dataset_id, "path": str(path), "cpu_s": extra["collect_cpu_s"]}
    summary.update({k: meta[k] for k in ("task", "behavior", "quality", "episodes", "steps")})
    summary.update({k: meta[k] for k in ("return_mean", "return_std", "tq")})
    out.print(
        f"wrote [bold]{dataset_id}[/]: {summary['episodes']} episodes, {summary['steps']} steps, "
        f"return {summary['return_mean']:.3f} ± {summary['return_std']:.3f}, "
        f"TQ {summary['tq']:.3f} ({summary['cpu_s']:.0f} s CPU)\n  at {path}"
    )
    if json_out:
        sys.stdout.write(json.dumps(summary) + "\n")


def _plant(task: str, params: str) -> Any:
    """The FurutaParams of ``--params`` for a Furuta task; None for a gym task, which refuses
    any but the default (its physics are its environment's)."""
    from ctrlbox.model import FurutaParams
    from ctrlbox.tasks import get_task

    if get_task(task).is_gym:
        if params != "paper":
            fail(f"--params: task {task!r} is a gymnasium environment with physics of its own")
        return None
    try:
        return FurutaParams.preset(params)
    except ValueError as exc:
        fail(f"--params: {exc}")


def _exit_now(code: int, message: str) -> NoReturn:
    """Print the one-line error and end the process at once.

    After PPO the interpreter's own shutdown (torch's and stable-baselines3's objects torn down)
    takes seconds (4 to 6 s measured on the 2-core VM, under load): a Ctrl-C must stop the
    command now. Nothing is left to clean up here: the temporary folders were removed when their
    blocks ended, and the dataset is only ever renamed into place whole.
    """
    import os

    from ctrlbox.console import err_console

    err_console.print(f"[bold red]error:[/] {message}", soft_wrap=True)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _ppo_config(task: str, n_envs: int, options: list[str] | None) -> Any:
    """The task's PPO settings (ctrlbox.learned.ppo.PPO_PRESETS) with the command line's over."""
    from ctrlbox.console import parse_kv
    from ctrlbox.controllers.base import ControllerError
    from ctrlbox.learned.ppo import ppo_config_for

    raw = parse_kv(options, "--ppo-option")
    if "extra" in raw or "n_envs" in raw:
        fail("--ppo-option cannot set extra or n_envs (use --ppo-envs)")
    try:
        return ppo_config_for(task, {"n_envs": n_envs, **raw})
    except (ControllerError, ValueError) as exc:
        fail(str(exc))


def _saved_policy(ref: str) -> Path:
    """The policy folder named by ``ref``: a folder, or the id of a dataset that holds one."""
    from ctrlbox.learned.datasets import DatasetError, dataset_path

    candidates = [Path(ref), Path(ref) / "behavior_policy"]
    if not Path(ref).exists():
        try:
            candidates.append(dataset_path(ref) / "behavior_policy")
        except DatasetError as exc:
            fail(str(exc))
    for folder in candidates:
        if (folder / "policy.json").is_file():
            return folder
    fail(f"no saved PPO policy at {ref} (expected policy.json and policy.safetensors)")


def datasets(
    json_out: Annotated[bool, typer.Option("--json", help="Print the list as JSON.")] = False,
) -> None:
    """List the local ctrlbox datasets: episodes, steps, return and trajectory quality (TQ).

    TQ places the mean episode return between the task's random policy (0) and the most an
    episode of the task can return (1). Example: ctrlbox datasets
    """
    from rich import box
    from rich.table import Table

    from ctrlbox.learned.datasets import dataset_root, list_datasets

    rows = [_mark_damage(r) for r in list_datasets()]
    if json_out:
        sys.stdout.write(json.dumps([r.as_dict() for r in rows]) + "\n")
        return
    console = make_console()
    if not rows:
        console.print(
            f"no ctrlbox datasets under {dataset_root()}; create one with ctrlbox collect"
        )
        return
    # The id is what a user types next (ctrlbox train --dataset ID): never cut. The task is part
    # of it. On a narrow terminal behaviour, quality and steps go on a line under the id, and the
    # return's std under its mean, so that a 42-character id and every number fit 80 columns.
    wide = console.width >= 110
    title = f"ctrlbox datasets under {dataset_root()}"
    if wide:
        table = Table(title=title, box=box.SIMPLE_HEAD)
    else:  # no box: its separators and edges would take 14 of the 80 columns
        table = Table(title=title, box=None, pad_edge=False, header_style="bold underline")
    table.add_column("id", no_wrap=True)
    if wide:
        table.add_column("behaviour")
        table.add_column("quality")
    columns = ("episodes", "steps", "return (mean ± std)") if wide else ("episodes", "return")
    for col in (*columns, "TQ"):
        table.add_column(col, justify="right", no_wrap=True)
    id_width = max(24, *(len(r.id) for r in rows))
    for r in rows:
        if r.error:
            labels, episodes, steps, ret, tq = [f"[red]{r.error}[/]", ""], "", "", "", ""
        else:
            labels, episodes, steps = [r.behavior_label, r.quality], str(r.episodes), str(r.steps)
            gap = " " if wide else "\n"  # narrow: the std under the mean
            ret, tq = f"{r.return_mean:.3f}{gap}± {r.return_std:.3f}", f"{r.tq:.3f}"
        if wide:
            table.add_row(r.id, *labels, episodes, steps, ret, tq)
        else:  # the labels wrap to the ids' width: a long one must not widen the column
            text = ", ".join(filter(None, [*labels, steps and f"{steps} steps"]))
            under = textwrap.fill(text, id_width, break_on_hyphens=False)
            table.add_row(f"{r.id}\n[dim]{under}[/]", episodes, ret, tq)
    console.print(table)


def _mark_damage(row: Any) -> Any:
    """``row`` with ``error`` set when its files do not hold what its metadata says.

    The metadata is written last, so a dataset cut short (a full disk, a copy interrupted, a file
    truncated or deleted later) still lists its full size: check every episode's folder and
    Arrow file (the IPC footer is at the end, so a cut file fails to open) and their step counts.
    """
    import dataclasses
    import json as _json

    import pyarrow as pa
    import pyarrow.ipc as ipc

    if row.error:
        return row
    data = Path(row.path) / "data"
    problems: list[str] = []
    steps = 0
    for episode in range(row.episodes):
        folder = data / str(episode)
        files = sorted(folder.glob("*.arrow"))
        if not files:
            problems.append(f"episode {episode} has no data")
            continue
        try:
            steps += int(_json.loads((folder / "metadata.json").read_text())["total_steps"])
            for file in files:
                with pa.memory_map(str(file)) as source:
                    ipc.open_file(source).read_all()
        except (OSError, ValueError, KeyError, pa.ArrowException) as exc:
            problems.append(f"episode {episode}: {exc}")
        if len(problems) >= 3:
            break
    if not problems and steps != row.steps:
        problems.append(f"{steps} steps on disk, {row.steps} in its metadata")
    if not problems:
        return row
    message = f"damaged ({'; '.join(problems)[:160]}): collect it again with --overwrite"
    return dataclasses.replace(row, error=message)
