"""Packed training: several cells of one model and shape trained in one process as one ensemble.

A pack is N cells that share the model (kind, options, compat), the dataset's shape (its task) and
the budget (epochs, steps, batch size, optimizer, warm-up, clip, precision); seeds, datasets and
checkpoint folders differ. Each member is the cell ``train()`` would train alone, step for step:

- **weights**: each member's model is built exactly as the lone cell builds it (``manual_seed`` of
  its seed, then ``make_model``); the ensemble stacks the members' weights with a leading member
  dimension. Its modules are the lone model's, with the leaf modules that hold weights swapped for
  grouped ones (:func:`build_ensemble`): a batched matmul (``torch.baddbmm``) per linear layer, a
  per-member layer norm, an offset lookup into stacked embedding tables, and for the LSTM the
  real ``nn.LSTM`` (``torch.func.functional_call`` on the member's slice of the weights: oneDNN's
  fused LSTM, N calls). The model's own ``predict`` runs unchanged on the members' batches
  concatenated along the batch dimension (member m's rows are ``m*B .. (m+1)*B``).
- **batches**: each member keeps its own numpy :class:`WindowSampler`, seeded with its seed; the
  pack concatenates the members' batches.
- **dropout**: ``nn.Dropout``, the attention's dropout and the LSTM's inter-layer dropout draw from
  torch's CPU generator. Each member holds a ``torch.Generator`` whose state is what the lone
  cell's global generator holds after its model was built, and every dropout draws its mask from
  the member's generator, in the lone cell's order and with its shapes (``bernoulli_(1 - p)`` on a
  tensor of the member's shape, as ATen's dropout does), so the masks are the lone cell's. The
  LSTM's dropout runs inside ``torch.lstm``: there the member's state is swapped into the global
  generator for the member's call and read back after it.
- **loss, clipping, optimizer**: the loss is each member's own MSE, as the lone cell computes it;
  the sum of the members' losses is backpropagated (a member's gradient is that of its own loss).
  Gradients are clipped per member (the norm over the member's slice of every gradient, as
  ``clip_grad_norm_`` takes it over the lone model's). AdamW is elementwise, so one AdamW over the
  stacked weights is N AdamWs; its moments are stacked the same way and a member's slice of them is
  its own optimizer state.
- **checkpoints**: after each epoch, and inside it every ``CHECKPOINT_EVERY_S`` as ``train()``
  saves, every member writes its own checkpoint, in the standard format (its weights as the lone
  model's ``state_dict``, its optimizer state as the lone AdamW's ``state_dict``, its sampler and
  generator states, the epoch's losses so far), and after each epoch its learning curve and its
  evaluation, as ``train()`` does. So ``ctrlbox train --resume`` continues any member alone, every
  loader reads it, and a killed pack resumes: members behind the others train (as a smaller pack)
  until they reach the next one's step, then the pack goes on together.

On the CPU a member's losses agree with the lone cell's to float rounding (the batched matmul and
the grouped reductions may round differently; tests/learned/test_pack.py measures it). A pack of 1
is the lone cell's own ``train()``. A learning-curve row of a member records ``pack_size`` and
``pack_train_cpu_seconds`` (the pack's); its ``train_cpu_seconds`` is its share, the pack's CPU
time divided by N.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn as nn

from ctrlbox.learned.train import TrainConfig

# TrainConfig fields a pack's members share; the others (seed, dataset, out, eval_episodes,
# target_return, return_scale) may differ.
SHARED = (
    "model",
    "epochs",
    "steps_per_epoch",
    "batch_size",
    "lr",
    "weight_decay",
    "warmup_steps",
    "grad_clip",
    "device",
    "compat",
    "threads",
    "model_options",
    "precision",
)


class PackError(ValueError):
    """Cells that cannot train as one pack (the message says which field differs)."""


def pack_key(cfg: TrainConfig, task: str) -> tuple:
    """Cells with equal keys can train as one pack: the shared fields, and the task (which fixes
    the observation and action sizes, the max action and the timestep-embedding size)."""
    import json

    shared = {name: getattr(cfg, name) for name in SHARED}
    return (task, json.dumps(shared, sort_keys=True, default=str))


# ---------------------------------------------------------------------- grouped modules


class Members:
    """What the grouped modules share: the member count and each member's dropout generator."""

    def __init__(self, generators: Sequence[torch.Generator]) -> None:
        self.generators = list(generators)
        self.n = len(self.generators)

    def dropout_noise(self, shape: Sequence[int], p: float, like: torch.Tensor) -> torch.Tensor:
        """The members' dropout noise for a (N·B, ...) input whose member part is ``shape``:
        each member's drawn from its generator as ATen's dropout draws it (``empty_like(x)
        .bernoulli_(1 - p).div_(1 - p)``), concatenated along the batch."""
        noise = torch.empty((self.n * shape[0], *shape[1:]), dtype=like.dtype)
        for part, g in zip(noise.chunk(self.n), self.generators, strict=True):
            part.bernoulli_(1 - p, generator=g)  # a contiguous block: drawn as the lone cell's
        return noise.div_(1 - p).to(like.device)

    def member_shape(self, x: torch.Tensor) -> tuple[int, ...]:
        return (x.shape[0] // self.n, *x.shape[1:])


def _stack(tensors: Sequence[torch.Tensor]) -> nn.Parameter:
    return nn.Parameter(torch.stack([t.detach() for t in tensors]).contiguous())


class GroupedLinear(nn.Module):
    """N linear layers: ``weight`` (N, out, in), ``bias`` (N, out); the input's batch dimension
    holds the members one after another, (N·B, ..., in) -> (N·B, ..., out), one batched matmul."""

    def __init__(self, members: Sequence[nn.Linear], n: int) -> None:
        super().__init__()
        self.n = n
        self.weight = _stack([m.weight for m in members])
        self.bias = _stack([m.bias for m in members]) if members[0].bias is not None else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape
        flat = x.reshape(self.n, -1, shape[-1])  # (N, B·..., in)
        if self.bias is None:
            y = torch.bmm(flat, self.weight.transpose(1, 2))
        else:
            y = torch.baddbmm(self.bias.unsqueeze(1), flat, self.weight.transpose(1, 2))
        return y.reshape(*shape[:-1], y.shape[-1])


class GroupedLayerNorm(nn.Module):
    """N layer norms (``weight``, ``bias`` (N, H)): each member's rows through ``layer_norm``
    with its own weights, exactly as the lone model computes them."""

    def __init__(self, members: Sequence[nn.LayerNorm], n: int) -> None:
        super().__init__()
        self.n = n
        self.normalized_shape = members[0].normalized_shape
        self.eps = members[0].eps
        self.weight = _stack([m.weight for m in members])
        self.bias = _stack([m.bias for m in members])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        parts = x.chunk(self.n)
        return torch.cat(
            [
                nn.functional.layer_norm(
                    part, self.normalized_shape, self.weight[m], self.bias[m], self.eps
                )
                for m, part in enumerate(parts)
            ]
        )


class GroupedEmbedding(nn.Module):
    """N embedding tables (``weight`` (N, E, H)): member m's indices look up its own table."""

    def __init__(self, members: Sequence[nn.Embedding], n: int) -> None:
        super().__init__()
        self.n = n
        self.num_embeddings = members[0].num_embeddings
        self.weight = _stack([m.weight for m in members])

    def forward(self, idx: torch.Tensor) -> torch.Tensor:
        shape = idx.shape
        offsets = torch.arange(self.n, device=idx.device) * self.num_embeddings
        flat = idx.reshape(self.n, -1) + offsets[:, None]  # (N, B·...)
        table = self.weight.reshape(-1, self.weight.shape[-1])  # (N·E, H)
        return nn.functional.embedding(flat, table).reshape(*shape, table.shape[-1])


class MemberDropout(nn.Module):
    """``nn.Dropout`` with each member's mask drawn from the member's generator."""

    def __init__(self, p: float, members: Members) -> None:
        super().__init__()
        self.p = float(p)
        self._members = [members]  # a list: not a submodule

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0:
            return x
        members = self._members[0]
        return x * members.dropout_noise(members.member_shape(x), self.p, x)


class PackAttention(nn.Module):
    """DT's causal self-attention for a pack. Without dropout it calls
    ``scaled_dot_product_attention`` as the lone model does; with dropout (training), the attention
    is computed as torch's math path computes it (q and k each scaled by sqrt(1/sqrt(d)), the mask
    added as -inf, softmax, dropout, times v), with the members' own dropout masks."""

    def __init__(self, member: nn.Module, grouped: dict[str, nn.Module], members: Members) -> None:
        super().__init__()
        self.n_head = member.n_head
        self.attn_dropout = float(member.attn_dropout)
        self.c_attn = grouped["c_attn"]
        self.c_proj = grouped["c_proj"]
        self.resid_dropout = grouped["resid_dropout"]
        self._members = [members]

    def forward(
        self, x: torch.Tensor, allowed: torch.Tensor, rows: slice = slice(None)
    ) -> torch.Tensor:
        B, T, H = x.shape
        q, k, v = self.c_attn(x).split(H, dim=2)
        q = q[:, rows]
        Tq = q.shape[1]
        hs = H // self.n_head
        q = q.view(B, Tq, self.n_head, hs).transpose(1, 2)  # (B, nh, Tq, hs)
        k = k.view(B, T, self.n_head, hs).transpose(1, 2)  # (B, nh, T, hs)
        v = v.view(B, T, self.n_head, hs).transpose(1, 2)  # (B, nh, T, hs)
        mask = allowed[:, :, rows]  # (B, 1, Tq, T)
        p = self.attn_dropout if self.training else 0.0
        if p == 0:
            y = nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        else:
            scale = (1.0 / hs**0.5) ** 0.5
            attn = torch.matmul(q * scale, k.transpose(-2, -1) * scale)  # (B, nh, Tq, T)
            attn = torch.softmax(attn.masked_fill(~mask, float("-inf")), dim=-1)
            members = self._members[0]
            attn = attn * members.dropout_noise(members.member_shape(attn), p, attn)
            y = torch.matmul(attn, v)
        y = y.transpose(1, 2).contiguous().view(B, Tq, H)
        return self.resid_dropout(self.c_proj(y))


class PackLSTM(nn.Module):
    """N ``nn.LSTM``s: the weights stacked under the LSTM's own names ((N, 4H, in) ...); each
    member's rows run through the real ``nn.LSTM`` (``torch.func.functional_call`` on a template)
    with the member's weights and, for the inter-layer dropout, its generator."""

    def __init__(self, members: Sequence[nn.LSTM], generators: Members) -> None:
        super().__init__()
        self._names = [name for name, _ in members[0].named_parameters()]
        for name in self._names:
            self.register_parameter(name, _stack([getattr(m, name) for m in members]))
        self._template = [members[0]]  # a list: not a submodule (its weights are not ours)
        self._members = [generators]
        self.batch_first = members[0].batch_first

    def forward(self, x: torch.Tensor, hx: Any = None) -> tuple[torch.Tensor, Any]:
        if hx is not None:
            raise ValueError("a pack's LSTM starts from zero state (as DLSTM trains)")
        template = self._template[0]
        template.train(self.training)
        members = self._members[0]
        outputs, hs, cs = [], [], []
        outer = torch.get_rng_state()
        try:
            for m, part in enumerate(x.chunk(members.n)):  # rows of member m (dim 0 either way)
                weights = {name: getattr(self, name)[m] for name in self._names}
                torch.set_rng_state(members.generators[m].get_state())
                try:
                    y, (h, c) = torch.func.functional_call(template, weights, (part,))
                finally:
                    members.generators[m].set_state(torch.get_rng_state())
                outputs.append(y)
                hs.append(h)
                cs.append(c)
        finally:
            torch.set_rng_state(outer)
        return torch.cat(outputs), (torch.cat(hs, dim=1), torch.cat(cs, dim=1))


def build_ensemble(models: Sequence[nn.Module], members: Members) -> nn.Module:
    """One module that computes all ``models`` (same kind and config) on their concatenated
    batches: a copy of the first with every leaf module that holds weights replaced by its grouped
    form. Its ``state_dict`` has the lone model's keys, each with a leading member dimension."""
    import copy

    n = len(models)
    ensemble = copy.deepcopy(models[0])
    _group(ensemble, list(models), "", members, n)
    names = [name for name, _ in models[0].named_parameters()]
    got = [name for name, _ in ensemble.named_parameters()]
    if names != got:  # the ensemble's weights must map one to one onto the lone model's
        raise PackError(f"the ensemble's parameters {got} differ from the model's {names}")
    return ensemble


def _group(module: nn.Module, models: list[nn.Module], prefix: str, members: Members, n: int):
    from ctrlbox.learned.models.dt import CausalSelfAttention

    for name, child in list(module.named_children()):
        path = f"{prefix}{name}"
        peers = [m.get_submodule(path) for m in models]
        if isinstance(child, CausalSelfAttention):
            grouped = {
                "c_attn": GroupedLinear([p.c_attn for p in peers], n),
                "c_proj": GroupedLinear([p.c_proj for p in peers], n),
                "resid_dropout": MemberDropout(child.resid_dropout.p, members),
            }
            new: nn.Module = PackAttention(child, grouped, members)
        elif isinstance(child, nn.Linear):
            new = GroupedLinear(peers, n)
        elif isinstance(child, nn.LayerNorm):
            new = GroupedLayerNorm(peers, n)
        elif isinstance(child, nn.Embedding):
            new = GroupedEmbedding(peers, n)
        elif isinstance(child, nn.Dropout):
            new = MemberDropout(child.p, members)
        elif isinstance(child, nn.LSTM):
            new = PackLSTM(peers, members)
        elif any(True for _ in child.parameters(recurse=False)):
            raise PackError(f"no grouped form of {type(child).__name__} ({path}) for a pack")
        else:
            _group(child, models, f"{path}.", members, n)
            continue
        module._modules[name] = new  # same place: the parameters keep the lone model's order


# ---------------------------------------------------------------------- one step


def pack_step(
    ensemble: nn.Module,
    optimizer: Any,
    scheduler: Any,
    batches: Sequence[tuple],
    grad_clip: float,
    device: str = "cpu",
    precision: str = "fp32",
) -> list[float]:
    """One gradient step of every member on its own batch (:func:`ctrlbox.learned.train
    .train_step` for each, at once); returns the members' losses."""
    n = len(batches)
    s, a, g, ts, mask = (
        torch.from_numpy(np.concatenate(parts)).to(device) for parts in zip(*batches, strict=True)
    )
    with torch.autocast(device, dtype=torch.bfloat16, enabled=precision == "bf16"):
        predicted = ensemble(s, a, g, ts, mask)  # (N·B, K, A)
    real = mask.unsqueeze(-1)
    losses = []
    for pred_m, a_m, real_m in zip(
        predicted.float().chunk(n), a.chunk(n), real.chunk(n), strict=True
    ):  # each member's loss as train_step computes it
        losses.append((((pred_m - a_m) ** 2) * real_m).sum() / (real_m.sum() * a_m.shape[-1]))
    optimizer.zero_grad(set_to_none=True)
    torch.stack(losses).sum().backward()
    clip_per_member(list(ensemble.parameters()), n, grad_clip)
    optimizer.step()
    scheduler.step()
    return [float(x) for x in torch.stack(losses).detach()]


def clip_per_member(params: list[torch.Tensor], n: int, max_norm: float) -> None:
    """``clip_grad_norm_`` for each member: the norm of member m's slice of every gradient
    (``torch.nn.utils.get_total_norm``), and those slices scaled as ``clip_grad_norm_`` scales."""
    grads = [p.grad for p in params if p.grad is not None]
    for m in range(n):
        sliced = [grad[m] for grad in grads]
        total = torch.nn.utils.get_total_norm(sliced)
        coef = torch.clamp(max_norm / (total + 1e-6), max=1.0)
        torch._foreach_mul_(sliced, coef)


# ---------------------------------------------------------------------- training


@dataclass
class _Member:
    run: Any  # ctrlbox.learned.train.Run
    generator: torch.Generator
    index: int  # its place in the caller's list


def saved_steps(cfg: TrainConfig) -> int:
    """Training steps the checkpoint at ``cfg.out`` holds (0 where there is none)."""
    from pathlib import Path

    from ctrlbox.learned.checkpoint import CheckpointError, checkpoint_info

    if not (Path(cfg.out) / "config.json").is_file():
        return 0
    try:
        return int(checkpoint_info(cfg.out)["meta"].get("step", 0))
    except (CheckpointError, TypeError, ValueError):
        return 0


def check_packable(cfgs: Sequence[TrainConfig]) -> None:
    """Refuse configs that cannot form one pack (with the field that differs)."""
    if not cfgs:
        raise PackError("a pack needs at least one cell")
    first = cfgs[0]
    for cfg in cfgs[1:]:
        for name in SHARED:
            if getattr(cfg, name) != getattr(first, name):
                raise PackError(
                    f"cells of one pack share {name}: {getattr(first, name)!r} and "
                    f"{getattr(cfg, name)!r} differ"
                )
    outs = [str(c.out) for c in cfgs]
    if len(set(outs)) != len(outs):
        raise PackError("each cell of a pack needs its own checkpoint folder (out)")


def train_pack(
    cfgs: Sequence[TrainConfig],
    resume: bool = False,
    on_step: Callable[[int, list[float]], None] | None = None,
    on_epoch: Callable[[int, dict], None] | None = None,
    eval_batch_size: int | None = None,
    on_eval: Callable[[int, int], None] | None = None,
) -> list[list[dict]]:
    """Train the cells ``cfgs`` as one pack; return each one's learning curve (in their order).

    ``resume``: members with a checkpoint continue it (those without start from scratch); members
    behind the others catch up first. ``on_step(step, losses)``, ``on_epoch(i, row)`` and
    ``on_eval(i, epoch)`` report progress, ``i`` the member's index in ``cfgs``. One cell, or a
    device other than the CPU (where dropout draws from another generator), trains through
    :func:`ctrlbox.learned.train.train`, one cell after another.
    """
    from ctrlbox.learned.train import resolve_device, train

    cfgs = list(cfgs)
    check_packable(cfgs)
    if len(cfgs) == 1 or resolve_device(cfgs[0].device) != "cpu":
        curves = []
        for i, cfg in enumerate(cfgs):
            curves.append(
                train(
                    cfg,
                    resume=resume and saved_steps(cfg) > 0,
                    on_step=None if on_step is None else lambda s, loss: on_step(s, [loss]),
                    on_epoch=None if on_epoch is None else lambda row, i=i: on_epoch(i, row),
                    eval_batch_size=eval_batch_size,
                    on_eval=None if on_eval is None else lambda e, i=i: on_eval(i, e),
                )
            )
        return curves
    done = [saved_steps(c) if resume else 0 for c in cfgs]
    curves: list[list[dict]] = [[] for _ in cfgs]
    total = cfgs[0].epochs * cfgs[0].steps_per_epoch
    while min(done) < total:
        # The members furthest behind train (as a pack of their own) up to the next ones.
        least = min(done)
        until = min([d for d in done if d > least] + [total])
        chosen = [i for i, d in enumerate(done) if d == least]
        got = _train_steps(
            [cfgs[i] for i in chosen],
            chosen,
            resume=least > 0,
            until=until,
            on_step=on_step,
            on_epoch=on_epoch,
            eval_batch_size=eval_batch_size,
            on_eval=on_eval,
        )
        for i, curve in zip(chosen, got, strict=True):
            curves[i], done[i] = curve, until
    for i, cfg in enumerate(cfgs):  # members that had all their epochs already
        if not curves[i]:
            curves[i] = _saved_curve(cfg)
    return curves


def _saved_curve(cfg: TrainConfig) -> list[dict]:
    import json
    from pathlib import Path

    return json.loads((Path(cfg.out) / "learning_curve.json").read_text())


def _train_steps(
    cfgs: list[TrainConfig],
    indices: list[int],
    resume: bool,
    until: int,
    on_step: Callable[[int, list[float]], None] | None,
    on_epoch: Callable[[int, dict], None] | None,
    eval_batch_size: int | None,
    on_eval: Callable[[int, int], None] | None,
) -> list[list[dict]]:
    """Train ``cfgs`` (all at the same step) as one pack up to step ``until``: evaluated at each
    epoch's end, saved inside an epoch as ``train()`` saves, and at ``until`` wherever it falls."""
    from ctrlbox.learned.train import EpochClock, SaveTimer, evaluation_row, prepare

    members = []
    for cfg, index in zip(cfgs, indices, strict=True):
        run = prepare(cfg, resume=resume)  # seeds torch's generator, as train() does
        generator = torch.Generator()
        generator.set_state(torch.get_rng_state())  # what the lone cell's dropout draws from
        members.append(_Member(run, generator, index))
    steps = {m.run.step for m in members}
    if len(steps) != 1:
        raise PackError(f"the members of a pack must be at the same step, got {sorted(steps)}")
    first = members[0].run
    cfg0 = first.cfg
    n = len(members)
    ensemble = build_ensemble(
        [m.run.model for m in members], Members([m.generator for m in members])
    )
    ensemble.to(first.device)
    optimizer = torch.optim.AdamW(ensemble.parameters(), lr=cfg0.lr, weight_decay=cfg0.weight_decay)
    warmup = max(1, cfg0.warmup_steps)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: min((s + 1) / warmup, 1.0))
    if first.step > 0:
        _load_optimizer(optimizer, scheduler, members)
    step, spe = first.step, cfg0.steps_per_epoch
    while step < until:
        epoch = step // spe
        end = min(until, (epoch + 1) * spe)
        ensemble.train()
        # each member's epoch so far (saved inside it by an earlier pack or run), and this one's
        clocks = [EpochClock(m.run.epoch_progress) for m in members]
        losses: list[list[float]] = []
        timer = SaveTimer()
        while step < end:
            batches = [m.run.sampler.batch(first.batch_size) for m in members]
            losses.append(
                pack_step(
                    ensemble,
                    optimizer,
                    scheduler,
                    batches,
                    cfg0.grad_clip,
                    first.device,
                    first.precision,
                )
            )
            step += 1
            if on_step is not None:
                on_step(step, losses[-1])
            if step < end and timer.due():
                _save_members(members, ensemble, optimizer, scheduler, clocks, losses, step)
        inside = step < (epoch + 1) * spe
        _save_members(members, ensemble, optimizer, scheduler, clocks, losses, step, inside)
        if inside:  # stopped inside the epoch, at another member's step
            break
        for member in members:
            run = member.run
            epoch_so_far, run.epoch_progress = run.epoch_progress, None  # _save_members set it
            run.save(member.generator.get_state())
            if on_eval is not None:
                on_eval(member.index, epoch + 1)
            row = evaluation_row(
                run,
                epoch,
                epoch_so_far["losses"],
                epoch_so_far["train_seconds"],
                epoch_so_far["train_cpu_seconds"],
                eval_batch_size,
            )
            row["pack_size"] = n
            row["pack_train_cpu_seconds"] = epoch_so_far["pack_train_cpu_seconds"]
            run.curve.append(row)
            run.save(member.generator.get_state(), curve=True)
            if on_epoch is not None:
                on_epoch(member.index, row)
    return [m.run.curve for m in members]


def _save_members(
    members: list[_Member],
    ensemble: nn.Module,
    optimizer: Any,
    scheduler: Any,
    clocks: list[Any],
    losses: list[list[float]],
    step: int,
    save: bool = True,
) -> None:
    """Every member's weights and optimizer state out of the pack into its lone model and AdamW,
    with its epoch so far (``clocks``: each one's ``EpochClock``); written to its checkpoint
    with ``save`` (inside an epoch; at its end the caller saves after the evaluation)."""
    per_member = np.asarray(losses, dtype=float).reshape(len(losses), len(members)).T
    for k, member in enumerate(members):
        run = member.run
        run.step = step
        _unpack_member(ensemble, optimizer, scheduler, member, k)
        run.epoch_progress = clocks[k].spent(per_member[k], pack=len(members))
        if save:
            run.save(member.generator.get_state())


def _load_optimizer(optimizer: Any, scheduler: Any, members: list[_Member]) -> None:
    """The members' saved AdamW states (each its lone optimizer's) stacked into the pack's."""
    lone = [m.run.optimizer.state_dict() for m in members]
    state = {}
    for j in range(len(lone[0]["param_groups"][0]["params"])):
        parts = [s["state"].get(j) for s in lone]
        if any(p is None for p in parts):
            continue
        state[j] = {
            "step": parts[0]["step"].clone(),
            "exp_avg": torch.stack([p["exp_avg"] for p in parts]),
            "exp_avg_sq": torch.stack([p["exp_avg_sq"] for p in parts]),
        }
    optimizer.load_state_dict({"state": state, "param_groups": lone[0]["param_groups"]})
    scheduler.load_state_dict(members[0].run.scheduler.state_dict())


def _unpack_member(ensemble: nn.Module, optimizer: Any, scheduler: Any, member: _Member, k: int):
    """Member ``k``'s weights and optimizer state, out of the pack into its lone model and AdamW
    (whose ``state_dict`` the checkpoint saves)."""
    run = member.run
    with torch.no_grad():
        for (name, p), (_, q) in zip(
            run.model.named_parameters(), ensemble.named_parameters(), strict=True
        ):
            if p.shape != q.shape[1:]:
                raise PackError(f"{name}: {tuple(p.shape)} against the pack's {tuple(q.shape)}")
            p.copy_(q[k])
    lone = run.optimizer
    for p, q in zip(
        lone.param_groups[0]["params"], optimizer.param_groups[0]["params"], strict=True
    ):
        grouped = optimizer.state.get(q)
        if not grouped:
            continue
        lone.state[p] = {
            "step": grouped["step"].clone(),
            "exp_avg": grouped["exp_avg"][k].clone(),
            "exp_avg_sq": grouped["exp_avg_sq"][k].clone(),
        }
    for group, packed in zip(lone.param_groups, optimizer.param_groups, strict=True):
        group.update({key: v for key, v in packed.items() if key != "params"})
    run.scheduler.load_state_dict(scheduler.state_dict())


__all__ = [
    "SHARED",
    "GroupedEmbedding",
    "GroupedLayerNorm",
    "GroupedLinear",
    "MemberDropout",
    "Members",
    "PackAttention",
    "PackError",
    "PackLSTM",
    "build_ensemble",
    "check_packable",
    "clip_per_member",
    "pack_key",
    "pack_step",
    "saved_steps",
    "train_pack",
]
