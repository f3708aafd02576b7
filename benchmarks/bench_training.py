"""Training throughput: cells per CPU-hour, one cell a process against packs of N cells.

A training step of each model at the paper's sizes and batch (K = 20; DT and DLSTM 128 wide, batch
64; BC 256 wide, batch 128), one thread, on a synthetic dataset (the cost does not depend on the
data), timed as the process's CPU time: a lone cell's step (``train_step``, what ``ctrlbox train``
runs), and a pack's step of N cells (``pack_step``, what ``--seeds`` and ``grid run --pack`` run),
per cell. In the same interleaved repeats: the references, the original DT's construction on
``transformers.GPT2Model`` (``gpt2_dt.py``) and the released DLSTM (``compat="release"``), each a
lone step. A cell is the grid's ``cpu`` budget, 6000 steps; cells per CPU-hour count training
only (each cell's evaluation, 30 episodes an epoch, comes on top, the same packed or not).

Then where a step's time goes: torch's profiler over a lone step and a pack's step of each model,
the matrix products (``mm``, ``addmm``, ``bmm``, ``baddbmm``, and oneDNN's fused LSTM layer, which
is its matrix products and its gate arithmetic in one kernel) against the rest.
"""

from __future__ import annotations

import time

import numpy as np
from timing import Row, Stat

CELL_STEPS = 6000  # the grid's cpu budget: 2 epochs of 3000 steps
SIZES = (2, 3, 4, 6)  # pack sizes measured (3 is the grid's default)
REPEATS = 5
MATMUL_OPS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm")
LSTM_OPS = ("aten::mkldnn_rnn_layer", "aten::mkldnn_rnn_layer_backward")


def synthetic_dataset():
    """Four random 1500-step trajectories and their normalization: the cost of a training step
    does not depend on the data (bench_learned.py's training rows use them too)."""
    from ctrlbox.learned.sampling import Trajectory, fit_normalization

    rng = np.random.default_rng(0)
    trajectories = [
        Trajectory(
            rng.normal(size=(1500, 6)).astype(np.float32),
            rng.uniform(-5, 5, (1500, 1)).astype(np.float32),
            np.full(1500, 0.004, np.float32),
        )
        for _ in range(4)
    ]
    return trajectories, fit_normalization(trajectories)


def _optimizer(params):
    import torch

    opt = torch.optim.AdamW(params, lr=3e-5, weight_decay=1e-4)
    return opt, torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)


def _lone(model, sampler, batch_size: int, precision: str = "fp32"):
    """A body: one lone training step (CPU ns, 1 cell-step)."""
    from ctrlbox.learned.train import train_step

    opt, sched = _optimizer(model.parameters())
    model.train()

    def body() -> tuple[int, int]:
        batch = sampler.batch(batch_size)
        t0 = time.process_time_ns()
        train_step(model, opt, sched, batch, 0.25, "cpu", precision)
        return time.process_time_ns() - t0, 1

    return body


def _packed(kind: str, n: int, trajectories, norm, batch_size: int, precision: str = "fp32"):
    """A body: one step of a pack of ``n`` cells (seeds 0..n-1) (CPU ns, n cell-steps)."""
    import torch

    from ctrlbox.learned.models import make_model
    from ctrlbox.learned.pack import Members, build_ensemble, pack_step
    from ctrlbox.learned.sampling import WindowSampler

    models, generators, samplers = [], [], []
    for seed in range(n):
        torch.manual_seed(seed)
        model, config = make_model(kind)
        models.append(model)
        generators.append(torch.Generator().manual_seed(seed))
        samplers.append(WindowSampler(trajectories, config.K, norm, 1500, seed))
    ensemble = build_ensemble(models, Members(generators))
    opt, sched = _optimizer(ensemble.parameters())
    ensemble.train()

    def body() -> tuple[int, int]:
        batches = [s.batch(batch_size) for s in samplers]
        t0 = time.process_time_ns()
        pack_step(ensemble, opt, sched, batches, 0.25, "cpu", precision)
        return time.process_time_ns() - t0, n

    return body, ensemble, opt, sched, samplers


def _interleave(bodies: dict, repeats: int) -> dict[str, np.ndarray]:
    """CPU ns per cell-step of each body, ``repeats`` times in rotating order (after a warm-up)."""
    import gc

    names = list(bodies)
    out = {name: np.empty(repeats) for name in names}
    for body in bodies.values():
        body()
    gc.disable()
    try:
        for r in range(repeats):
            for name in names[r % len(names) :] + names[: r % len(names)]:
                ns, units = bodies[name]()
                out[name][r] = ns / units
    finally:
        gc.enable()
    return out


def _profile(step, steps: int = 3) -> tuple[float, float, float]:
    """Shares of a step's CPU time: matrix products, oneDNN's fused LSTM layer, the rest."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            step()
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    mm = sum(e.self_cpu_time_total for e in events if e.key in MATMUL_OPS)
    lstm = sum(e.self_cpu_time_total for e in events if e.key in LSTM_OPS)
    return mm / total, lstm / total, 1 - (mm + lstm) / total


def bench_training(repeats: int = REPEATS, sizes: tuple[int, ...] = SIZES) -> list[Row]:
    import torch

    from ctrlbox.learned.models import make_model
    from ctrlbox.learned.sampling import WindowSampler
    from ctrlbox.learned.train import PAPER_BATCH, bf16_supported, keep_freed_memory

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    keep_freed_memory()  # as `ctrlbox train` does on the CPU
    trajectories, norm = synthetic_dataset()
    precision = "bf16" if bf16_supported("cpu") else "fp32"
    rows: list[Row] = []
    lines = []
    profiles = []
    for kind in ("dt", "dlstm", "bc"):
        batch = PAPER_BATCH[kind]
        torch.manual_seed(0)
        model, config = make_model(kind)
        sampler = WindowSampler(trajectories, config.K, norm, 1500, 0)
        bodies = {f"{kind} single": _lone(model, sampler, batch, precision)}
        packs = {}
        for n in sizes:
            packs[n] = _packed(kind, n, trajectories, norm, batch, precision)
            bodies[f"{kind} pack {n}"] = packs[n][0]
        ref = None
        if kind == "dt":
            try:
                from gpt2_dt import GPT2DecisionTransformer

                torch.manual_seed(0)
                ref = "ref: dt GPT2Model single"
                bodies[ref] = _lone(GPT2DecisionTransformer(), sampler, batch, precision)
            except ImportError:
                print("no transformers here: the GPT-2 reference DT is left out")
        elif kind == "dlstm":
            torch.manual_seed(0)
            ref = "ref: dlstm release single"
            bodies[ref] = _lone(make_model(kind, compat="release")[0], sampler, batch, precision)
        ns = _interleave(bodies, repeats)
        single = ns[f"{kind} single"]
        per_hour = {name: 3600e9 / (v * CELL_STEPS) for name, v in ns.items()}
        best = max(sizes, key=lambda n: np.median(per_hour[f"{kind} pack {n}"]))
        for name, values in per_hour.items():
            speedup = None if name == f"{kind} single" else Stat.of(single / ns[name])
            note = f"{np.median(ns[name]) / 1e6:.0f} ms CPU a cell-step, {precision}"
            if name == f"{kind} pack {best}":
                note += "; the best N"
            rows.append(
                Row(
                    "training cells",
                    name,
                    "cells/CPU-h",
                    Stat.of(values),
                    reference=f"{kind} single",
                    speedup=speedup,
                    note=note,
                )
            )
        three = f"{kind} pack 3" if 3 in sizes else f"{kind} pack {sizes[0]}"
        line = (
            f"  {kind:5s}: single {np.median(per_hour[f'{kind} single']):5.1f} cells/CPU-h; "
            f"{three.split()[-2]} {three.split()[-1]} {np.median(per_hour[three]):5.1f} "
            f"({np.median(single / ns[three]):.2f}x); best N = {best}: "
            f"{np.median(per_hour[f'{kind} pack {best}']):5.1f} "
            f"({np.median(single / ns[f'{kind} pack {best}']):.2f}x)"
        )
        if ref is not None:
            line += (
                f"; {ref[5:]} {np.median(per_hour[ref]):5.1f} (single/ref "
                f"{np.median(ns[ref] / single):.2f}x, pack {best}/ref "
                f"{np.median(ns[ref] / ns[f'{kind} pack {best}']):.2f}x)"
            )
        lines.append(line)
        # where the time goes: a lone step and a pack's step of 3
        lone_step = bodies[f"{kind} single"]
        pack3 = packs[3 if 3 in sizes else sizes[0]][0]
        profiles.append((kind, "single", _profile(lone_step)))
        profiles.append((kind, f"pack {3 if 3 in sizes else sizes[0]}", _profile(pack3)))
        del packs, bodies
    print(
        f"\nTraining, cells per CPU-hour (a cell: {CELL_STEPS} steps, training only, one thread):"
    )
    print("\n".join(lines))
    print("\nWhere a training step's CPU time goes (torch profiler, self time):")
    for kind, what, (mm, lstm, rest) in profiles:
        fused = f", fused LSTM layers {lstm:4.0%}" if lstm else ""
        print(f"  {kind:5s} {what:7s}: matrix products {mm:4.0%}{fused}, the rest {rest:4.0%}")
    torch.set_num_threads(threads)
    return rows


if __name__ == "__main__":
    from timing import format_table

    print(format_table(bench_training()))
