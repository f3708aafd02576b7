"""Offline training of DT / DLSTM / BC on a ctrlbox dataset: the loop, top to bottom.

The recipe is the original Decision Transformer's: AdamW (weight decay 1e-4), linear warm-up,
gradient clipping at 0.25, MSE on the actions of the real (unpadded) steps, state normalization,
undiscounted returns-to-go, trajectories sampled proportional to their length. After each epoch the
checkpoint is written (atomically) and evaluated in simulation, all episodes batched, through the
same controller adapter that ``ctrlbox run --controller dt`` uses; the learning curve goes to
``learning_curve.json`` next to it. Inside an epoch the training state is saved every
``CHECKPOINT_EVERY_S`` too, so a kill loses at most that much training, and a resumed run goes on
from the step it saved exactly as if it had not stopped. On the CPU a fixed seed gives the same
weights every time.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import ctrlbox.values as values
from ctrlbox.atomic import write_json
from ctrlbox.doctor import BF16_FLAGS
from ctrlbox.learned.choices import COMPATS, DEVICES, KINDS, PRECISIONS

PAPER_BATCH = {"dt": 64, "dlstm": 64, "bc": 128}
# The training precision where none is asked for (train, grid, report). bf16 because one cell per
# model trained both ways returned the same (stabilize, 0.5 V data: DT 5.9879 vs 5.9879, DLSTM
# 5.9856 vs 5.9856, BC 5.9855 vs 5.9855) in 1.7-1.9x less CPU time; the pairs are in
# analysis/results/cpu and cpu-bf16. It falls back to fp32 on CPUs without AVX-512 bf16 or AMX
# (resolve_precision), where bf16 is emulated and slower.
DEFAULT_PRECISION = "bf16"
LOSS_BLOCK = 100  # steps a point of a learning curve's loss trace averages
# Inside an epoch the training state is saved at least this often (seconds of training), so that a
# kill (a session's end, a power cut) loses at most this much; $CTRLBOX_CHECKPOINT_EVERY_S sets it
# (0: after every step). An epoch's end always saves.
CHECKPOINT_EVERY_S = 600.0
CHECKPOINT_EVERY_ENV = "CTRLBOX_CHECKPOINT_EVERY_S"


def checkpoint_every_s() -> float:
    """Seconds between the saves inside an epoch: ``$CTRLBOX_CHECKPOINT_EVERY_S`` or the default."""
    raw = os.environ.get(CHECKPOINT_EVERY_ENV, "").strip()
    if not raw:
        return CHECKPOINT_EVERY_S
    try:
        every = float(raw)
    except ValueError:
        every = math.nan
    if not (math.isfinite(every) and every >= 0):
        raise ValueError(
            f"{CHECKPOINT_EVERY_ENV} must be a number of seconds >= 0, got {raw!r}: "
            f"unset it for the default ({CHECKPOINT_EVERY_S:g})"
        )
    return every


@dataclass
class TrainConfig(values.Checked):
    """What ``ctrlbox train`` runs; defaults are the paper's (docs/architecture.md)."""

    model: str = values.field(choices=KINDS)
    dataset: str = values.field()
    out: str = values.field()
    epochs: int = values.field(2, 1, 1_000_000)
    steps_per_epoch: int = values.field(3000, 1, 100_000_000)
    batch_size: int = values.field(0, 0, 1_000_000)  # 0: the paper's (64, BC 128)
    lr: float = values.field(3e-5, 0.0, 1.0, low_open=True)
    weight_decay: float = values.field(1e-4, 0.0, 1.0)
    warmup_steps: int = values.field(10_000, 0, 100_000_000)
    grad_clip: float = values.field(0.25, 0.0, low_open=True)
    seed: int = values.field(0, 0, 2**32 - 1)
    device: str = values.field("auto", choices=DEVICES)
    compat: str = values.field("paper", choices=COMPATS)
    eval_episodes: int = values.field(30, 1, 100_000)
    target_return: float = values.field(0.0, 0.0)  # 0: the best return in the dataset
    # returns-to-go are divided by it; 0: the task's (Furuta 1, gym 100)
    return_scale: float = values.field(0.0, 0.0)
    # torch CPU threads; with 2 OpenMP threads on a 2-core machine small models crawl
    threads: int = values.field(1, 0, 1024)
    model_options: dict[str, Any] = field(default_factory=dict)
    # fp32, or bf16 (autocast; AVX-512 bf16 / AMX, or CUDA)
    precision: str = values.field(DEFAULT_PRECISION, choices=PRECISIONS)


def resolve_device(name: str) -> str:
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA device here (use auto or cpu)")
    if name not in ("cpu", "cuda"):
        raise ValueError(f"device must be auto, cpu or cuda, got {name!r}")
    return name


def bf16_supported(device: str) -> bool:
    """True where bf16 autocast is fast: CUDA, or a CPU with AVX-512 bf16 or AMX (Linux flags).

    Elsewhere torch still runs bf16 on the CPU, but emulated and slower than fp32.
    """
    if device == "cuda":
        import torch

        return bool(torch.cuda.is_bf16_supported())
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return any(f" {flag}" in flags for flag in BF16_FLAGS)


def resolve_precision(name: str, device: str) -> tuple[str, str | None]:
    """The precision to train in and, when it differs from ``name``, a note saying why."""
    if name not in PRECISIONS:
        raise ValueError(f"unknown precision {name!r}; valid: {', '.join(PRECISIONS)}")
    if name == "bf16" and not bf16_supported(device):
        return "fp32", f"bf16 is not fast on this {device} (no AVX-512 bf16 or AMX): using fp32"
    return name, None


def keep_freed_memory() -> bool:
    """Have glibc's malloc keep freed blocks for reuse instead of unmapping them; True if it did.

    The LSTM's backward allocates and frees buffers of a few MB every step. Above glibc's mmap
    threshold each one is a fresh mapping, zero-filled page by page on first touch: on the project's
    2-core VM a fifth of DLSTM's training time went to those page faults (5.2 steps/s with them,
    6.6 without). Raising the mmap and trim thresholds (32 MB, 1 GB) keeps the blocks in the heap.
    A no-op elsewhere (other C libraries, other systems).
    """
    import ctypes
    import sys

    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3  # glibc's malloc.h
    return bool(mallopt(m_mmap_threshold, 32 << 20)) and bool(mallopt(m_trim_threshold, 1 << 30))


@dataclass
class Run:
    """One cell's training as :func:`train` sets it up (:func:`prepare`): its data, model,
    optimizer, sampler and progress. :mod:`ctrlbox.learned.pack` trains several at once."""

    cfg: TrainConfig
    device: str
    precision: str
    info: dict
    norm: Any
    target_return: float
    model: Any
    model_cfg: Any
    sampler: Any
    optimizer: Any
    scheduler: Any
    batch_size: int
    curve: list[dict]
    step: int
    # Inside an epoch, what its steps so far did: their losses and the seconds they took
    # (``train_seconds``, ``train_cpu_seconds``; a pack's member also ``pack_train_cpu_seconds``).
    # None at an epoch's end.
    epoch_progress: dict | None = None

    @property
    def out(self) -> Path:
        return Path(self.cfg.out)

    def meta(self) -> dict:
        return {
            "task": self.info["task"],
            "dataset_id": self.cfg.dataset,
            **self.norm.to_json(),
            "target_return": self.target_return,
            "step": self.step,
            "train_config": asdict(self.cfg),
        }

    def training_state(self, torch_rng: Any) -> dict:
        """What ``--resume`` needs; ``torch_rng``: the state of the generator dropout draws from."""
        return {
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "sampler_rng": json.dumps(self.sampler.rng.bit_generator.state),
            "torch_rng": torch_rng,
            "learning_curve": json.dumps(self.curve),
            "epoch_progress": json.dumps(self.epoch_progress),
        }

    def save(self, torch_rng: Any, curve: bool = False) -> None:
        """Write the checkpoint (atomically) and, with ``curve``, ``learning_curve.json``."""
        from ctrlbox.learned.checkpoint import save_checkpoint

        training = self.model.training
        self.model.eval()
        state = self.training_state(torch_rng)
        save_checkpoint(
            self.out, self.model.cpu(), self.model_cfg, self.meta(), training_state=state
        )
        self.model.to(self.device)
        self.model.train(training)  # a save inside an epoch leaves dropout as it was
        if curve:
            write_json(self.out / "learning_curve.json", self.curve, indent=1)


class SaveTimer:
    """Whether a save inside an epoch is due: ``checkpoint_every_s()`` since the last one (or
    since the timer was made, at the epoch's start)."""

    def __init__(self) -> None:
        self.every, self.last = checkpoint_every_s(), time.monotonic()

    def due(self) -> bool:
        """True once the interval has passed, and the next interval starts from now."""
        if time.monotonic() - self.last < self.every:
            return False
        self.last = time.monotonic()
        return True


class EpochClock:
    """An epoch's training so far: the losses and seconds a saved run had spent on it (``saved``,
    its ``epoch_progress``) and what this process has added since it was made."""

    def __init__(self, saved: dict | None) -> None:
        self.saved = saved or {}
        self.started, self.cpu_started = time.perf_counter(), time.process_time()

    @property
    def steps_before(self) -> int:
        return len(self.saved.get("losses", []))

    def spent(self, losses: Sequence[float], pack: int = 0) -> dict:
        """The epoch so far with ``losses`` added: an ``epoch_progress``. In a pack of ``pack``
        members a member's CPU seconds are its share, and the pack's are kept beside them."""
        wall = time.perf_counter() - self.started
        cpu = time.process_time() - self.cpu_started
        saved = self.saved
        out = {
            "losses": [*saved.get("losses", []), *map(float, losses)],
            "train_seconds": saved.get("train_seconds", 0.0) + wall,
            "train_cpu_seconds": saved.get("train_cpu_seconds", 0.0) + cpu / max(1, pack),
        }
        if pack:
            out["pack_train_cpu_seconds"] = saved.get("pack_train_cpu_seconds", 0.0) + cpu
        return out


def prepare(cfg: TrainConfig, resume: bool = False) -> Run:
    """Load the data, build the model (torch seeded with ``cfg.seed`` first), the sampler and the
    optimizer; with ``resume``, restore them from the checkpoint in ``cfg.out`` (torch's generator
    too). Leaves torch's CPU generator where the first training step's dropout draws from it."""
    import torch

    from ctrlbox.learned.checkpoint import load_checkpoint, load_training_state
    from ctrlbox.learned.datasets import dataset_info, load_episodes
    from ctrlbox.learned.models import make_model
    from ctrlbox.learned.sampling import (
        WindowSampler,
        fit_normalization,
        trajectories_from_episodes,
    )

    device = resolve_device(cfg.device)
    precision, _ = resolve_precision(cfg.precision, device)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    if device == "cpu":
        keep_freed_memory()
    out = Path(cfg.out)
    info = dataset_info(cfg.dataset)
    trajectories = trajectories_from_episodes(load_episodes(cfg.dataset))
    from ctrlbox.tasks import get_task

    norm = fit_normalization(trajectories, cfg.return_scale or get_task(info["task"]).return_scale)
    best = max(float(t.rewards.sum()) for t in trajectories)
    target_return = cfg.target_return or best

    torch.manual_seed(cfg.seed)
    model, model_cfg = make_model(  # max action and timestep-embedding size: the task's
        cfg.model,
        task=info["task"],
        state_dim=trajectories[0].observations.shape[1],
        act_dim=trajectories[0].actions.shape[1],
        compat=cfg.compat,
        **cfg.model_options,
    )
    model.to(device)
    # Steps per training sequence: K, unless the model config asks for longer ones (DLSTM's
    # train_sequence, for streaming inference; see learned/models/dlstm.py).
    sequence = getattr(model_cfg, "sequence_length", model_cfg.K)
    sampler = WindowSampler(
        trajectories, sequence, norm, getattr(model_cfg, "max_ep_len", 1 << 30), cfg.seed
    )
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    warmup = max(1, cfg.warmup_steps)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: min((s + 1) / warmup, 1.0))
    batch_size = cfg.batch_size or PAPER_BATCH[cfg.model]
    curve: list[dict] = []
    step, progress = 0, None
    if resume:
        saved, _, meta = load_checkpoint(out, expect_kind=cfg.model, expect_task=info["task"])
        state = load_training_state(out)
        if state is None:
            raise ValueError(f"{out} holds no training state to resume from")
        model.load_state_dict(saved.state_dict())
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        sampler.rng.bit_generator.state = json.loads(state["sampler_rng"])
        torch.set_rng_state(state["torch_rng"])
        curve, step = json.loads(state["learning_curve"]), int(meta["step"])
        progress = json.loads(state.get("epoch_progress", "null")) or None
        if progress is not None and not (
            isinstance(progress, dict) and isinstance(progress.get("losses"), list)
        ):
            raise ValueError(f"{out}: its epoch_progress is damaged: train afresh in another --out")
        inside = step % cfg.steps_per_epoch
        if len((progress or {}).get("losses", [])) != inside:
            raise ValueError(
                f"{out} holds step {step}, {inside} steps into an epoch of "
                f"{cfg.steps_per_epoch}, but not their losses: it was saved with another "
                "--steps-per-epoch; resume it with that, or train afresh in another --out"
            )
    return Run(
        cfg, device, precision, info, norm, target_return, model, model_cfg, sampler, optimizer,
        scheduler, batch_size, curve, step, progress,
    )  # fmt: skip


def evaluation_row(
    run: Run,
    epoch: int,
    losses: list[float],
    train_s: float,
    train_cpu_s: float,
    eval_batch_size: int | None = None,
) -> dict:
    """Evaluate the checkpoint of ``run`` after ``epoch`` (0-based); its learning-curve row."""
    cfg = run.cfg
    eval_started = time.perf_counter()
    returns = evaluate_checkpoint(  # a DLSTM in the paper's window mode, not streaming
        run.out,
        run.info["task"],
        cfg.eval_episodes,
        seed=10_000 + epoch,
        batch_size=eval_batch_size,
        options={"streaming": False},
        params=run.info.get("params"),  # the plant the dataset was collected on
    )
    return {
        "epoch": epoch + 1,
        "step": run.step,
        "loss": float(np.mean(losses)),
        "return_mean": float(np.mean(returns)),
        "return_std": float(np.std(returns)),
        "train_seconds": train_s,
        "train_cpu_seconds": train_cpu_s,
        "eval_seconds": time.perf_counter() - eval_started,
        "steps_per_second": cfg.steps_per_epoch / train_s,
        "precision": run.precision,
        "returns": [float(r) for r in returns],
        # the loss curve inside the epoch: means over blocks of LOSS_BLOCK steps
        "loss_blocks": [
            float(np.mean(losses[i : i + LOSS_BLOCK])) for i in range(0, len(losses), LOSS_BLOCK)
        ],
    }


def train(
    cfg: TrainConfig,
    resume: bool = False,
    on_step: Callable[[int, float], None] | None = None,
    on_epoch: Callable[[dict], None] | None = None,
    eval_batch_size: int | None = None,
    on_eval: Callable[[int], None] | None = None,
) -> list[dict]:
    """Train, evaluate after each epoch, checkpoint; return the learning curve (one row an epoch).

    ``on_step(step, loss)`` and ``on_epoch(row)`` report progress (the CLI's progress bar);
    ``on_eval(epoch)`` is called when an epoch's steps are done and its evaluation begins.
    ``eval_batch_size`` episodes are simulated at once (default: all of them); 1 evaluates one
    episode a forward pass, as the released code did. Each row keeps the episode returns.
    Several cells of one model and budget can train in one process: :mod:`ctrlbox.learned.pack`.
    """
    import torch

    run = prepare(cfg, resume)
    model = run.model
    checkpoint_every_s()  # a wrong $CTRLBOX_CHECKPOINT_EVERY_S is refused before any step
    first_epoch = run.step // cfg.steps_per_epoch
    for epoch in range(first_epoch, cfg.epochs):
        model.train()
        clock = EpochClock(run.epoch_progress)  # a resumed epoch's steps so far, and from here
        losses: list[float] = []
        timer = SaveTimer()
        while clock.steps_before + len(losses) < cfg.steps_per_epoch:
            batch = run.sampler.batch(run.batch_size)
            losses.append(
                train_step(
                    model,
                    run.optimizer,
                    run.scheduler,
                    batch,
                    cfg.grad_clip,
                    run.device,
                    run.precision,
                )
            )
            run.step += 1
            if on_step is not None:
                on_step(run.step, losses[-1])
            inside = clock.steps_before + len(losses) < cfg.steps_per_epoch
            if inside and timer.due():
                run.epoch_progress = clock.spent(losses)
                run.save(torch.get_rng_state())
        timing = clock.spent(losses)
        run.epoch_progress = None
        run.save(torch.get_rng_state())
        if on_eval is not None:
            on_eval(epoch + 1)
        row = evaluation_row(
            run,
            epoch,
            timing["losses"],
            timing["train_seconds"],
            timing["train_cpu_seconds"],
            eval_batch_size,
        )
        run.curve.append(row)
        run.save(torch.get_rng_state(), curve=True)
        if on_epoch is not None:
            on_epoch(row)
    return run.curve


def train_step(
    model: Any,
    optimizer: Any,
    scheduler: Any,
    batch: tuple,
    grad_clip: float,
    device: str = "cpu",
    precision: str = "fp32",
) -> float:
    """One gradient step on a sampler batch: MSE on the actions of real steps; returns the loss.

    With ``precision="bf16"`` the forward pass runs under ``torch.autocast`` (matrix products in
    bf16, weights, optimizer and loss in fp32).
    """
    import torch

    s, a, g, ts, mask = (torch.from_numpy(x).to(device) for x in batch)
    with torch.autocast(device, dtype=torch.bfloat16, enabled=precision == "bf16"):
        predicted = model(s, a, g, ts, mask)  # (B, K, A)
    real = mask.unsqueeze(-1)  # (B, K, 1): loss on real steps only
    loss = (((predicted.float() - a) ** 2) * real).sum() / (real.sum() * a.shape[-1])
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    optimizer.step()
    scheduler.step()
    return loss.item()


def evaluate_checkpoint(
    checkpoint: str | Path,
    task: str,
    episodes: int = 30,
    seed: int = 0,
    target_return: float = 0.0,
    handover: str | None = None,
    batch_size: int | None = None,
    options: dict[str, Any] | None = None,
    params: Any = None,
) -> np.ndarray:
    """Returns of ``episodes`` simulated episodes of a checkpoint's policy, ``batch_size`` at a
    time (default: all at once; 1 runs them one after another, a forward pass per episode).
    ``options`` go to the learned controller (e.g. ``{"streaming": True}``). ``params``: a Furuta
    task's plant, FurutaParams or its fields as a dataset records them (default the paper's rig).

    A gym task (``pendulum``, ``inverted-pendulum``) runs on its gymnasium environments through
    the vector API (the ``gymnasium`` target); ``handover`` is for Furuta tasks.
    """
    from ctrlbox.controllers.handover import HandoverSupervisor
    from ctrlbox.learned.checkpoint import checkpoint_info
    from ctrlbox.learned.collect import control_context
    from ctrlbox.loop import simulate
    from ctrlbox.model import FurutaParams
    from ctrlbox.registry import make_controller
    from ctrlbox.tasks import get_task

    kind = checkpoint_info(checkpoint)["kind"]
    spec = get_task(task)
    if spec.is_gym and handover is not None:
        raise ValueError(f"a handover works on the Furuta tasks, not on {spec.name!r}")
    if isinstance(params, dict):
        params = FurutaParams(**params)
    ctx = control_context(spec, params)
    controller = make_controller(  # threads=0: the trainer's thread setting stays
        kind,
        ctx,
        checkpoint=str(checkpoint),
        target_return=target_return,
        threads=0,
        **(options or {}),
    )
    if handover is not None:
        controller = HandoverSupervisor(controller, make_controller(handover, ctx))
    result = simulate(controller, spec, episodes, seed, batch_size or episodes, model=ctx.model)
    return result.returns
