"""Learned policies: per-step latency through the controller adapter, and training speed.

Latency: batch 1, one thread, the paper's configs (K = 20), p50, p99 and max over 10,000 single
calls each, for BC, DLSTM (window and streaming) and DT with torch and with ONNX Runtime, through
the same adapter ``ctrlbox run`` uses (observation mapping, normalization, ring buffers
included), beside the p99 targets, and what each tail is made of (timing.TailProbe: CPU time,
context switches, page faults, collections). The
references run in the same rounds, interleaved with ctrlbox's rows so a slow phase of a shared
machine slows all of them: a DT built on ``transformers.GPT2Model`` as the original code builds
it (``gpt2_dt.py``, fed the same window), and the LSTM fed as the released code feeds it (a
``compat="release"`` DLSTM through the adapter: ``batch_first=False`` over (B, 3K, H)). Then
where the time goes: the model alone (torch call, ONNX Runtime call) against the whole adapter
step, and the model's FLOPs at batch 1 against batch 32 (per window), which separates per-op
overhead from arithmetic. Weights are untrained: the cost does not depend on them. Training:
gradient steps per second at the paper's batch sizes.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
from timing import Row, Stat, TailProbe, interleave, time_rows

CALLS = 10_000  # steps of each ctrlbox controller: its p99 and max from 10,000 steps
REF_CALLS = 1_000  # steps of each reference, model-only and machine row
ROUNDS = 20  # rows interleave in rounds, each row's steps of a round back to back
TRAIN_STEPS = 10
P99_TARGETS_MS = {"bc": 0.05, "dlstm": 1.0, "dt": 1.0, "dlstm streaming": 0.1}  # architecture.md
LATENCY: list[dict] = []  # per-step latency rows of the last run, for `run.py --save`


def _checkpoint(kind: str, folder: Path, onnx: bool = True, **config) -> None:
    from ctrlbox.learned.checkpoint import save_checkpoint
    from ctrlbox.learned.export import export_onnx
    from ctrlbox.learned.models import make_model

    model, config = make_model(kind, **config)
    meta = {
        "task": "stabilize",
        "state_mean": [0.0] * 6,
        "state_std": [1.0] * 6,
        "target_return": 6.0,
    }
    save_checkpoint(folder, model.eval(), config, meta)
    if onnx:
        export_onnx(folder, folder / "policy.onnx")


def _gpt2_step(window: tuple) -> object:
    """One step of the GPT-2 reference DT on a filled window (batch 1), as the original code's
    ``get_action`` reads it: the whole window through the model, the last state token's action."""
    import torch
    from gpt2_dt import GPT2DecisionTransformer

    model = GPT2DecisionTransformer().eval()
    tensors = [torch.from_numpy(np.ascontiguousarray(a)) for a in window]

    def step() -> None:
        with torch.inference_mode():
            model(*tensors)[:, -1]

    return step


def _lstm_flops(config) -> float:
    """FLOPs of a DLSTM window step: 3K - 1 tokens through n_layer LSTM layers (8 gemv products
    of H x H per token and layer, 2 FLOPs a multiply-add); embeddings and head are negligible."""
    tokens = 3 * config.K - 1
    return 2.0 * 8 * config.hidden * config.hidden * tokens * config.n_layer


def _flops(model, config, window) -> float:
    """FLOPs of ``model.act`` on ``window`` (torch's counter; LSTMs counted analytically)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    tensors = [torch.from_numpy(np.ascontiguousarray(a)) for a in window]
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        model.act(*tensors)
    flops = float(counter.get_total_flops())
    if hasattr(model, "lstm"):
        flops += _lstm_flops(config)
    return flops


def _percentiles(ms: np.ndarray) -> tuple[float, float]:
    return float(np.median(ms)), float(np.percentile(ms, 99))


def bench_latency(calls: int = CALLS) -> list[Row]:
    """Per-step latency rows (and the printed table with ratios and the breakdown)."""
    import torch

    from ctrlbox import FurutaModel
    from ctrlbox.controllers.base import ControlContext
    from ctrlbox.registry import make_controller

    ctx = ControlContext(FurutaModel(), 0.004, task="stabilize")
    x = np.array([[0.05, np.pi - 0.05, 0.1, -0.1]])
    reward = np.zeros(1)
    steps: dict[str, object] = {}  # name -> a callable doing one control step
    controllers = {}
    with tempfile.TemporaryDirectory() as tmp:
        for kind in ("bc", "dlstm", "dt"):
            _checkpoint(kind, Path(tmp) / kind)
        _checkpoint("dlstm", Path(tmp) / "release", onnx=False, compat="release")
        specs = {
            "bc (torch)": ("bc", "bc", {}),
            "bc (onnx)": ("bc", "bc", {"runtime": "onnx"}),
            "dlstm window (torch)": ("dlstm", "dlstm", {"streaming": False}),
            "dlstm window (onnx)": ("dlstm", "dlstm", {"streaming": False, "runtime": "onnx"}),
            "dlstm streaming (torch)": ("dlstm", "dlstm", {"streaming": True}),
            "dlstm streaming (onnx)": ("dlstm", "dlstm", {"streaming": True, "runtime": "onnx"}),
            "ref: dlstm release (torch)": ("dlstm", "release", {}),
            "dt (torch)": ("dt", "dt", {}),
            "dt (onnx)": ("dt", "dt", {"runtime": "onnx"}),
        }
        for name, (kind, folder, options) in specs.items():
            ctrl = make_controller(kind, ctx, checkpoint=str(Path(tmp) / folder), **options)
            ctrl.reset(1)
            for _ in range(50):  # warm-up, and the window fills
                ctrl(x, reward)
            controllers[name] = ctrl
            steps[name] = lambda c=ctrl: c(x, reward)
        dt = controllers["dt (torch)"]
        window = dt._windows[(dt._t - 1) % dt.K]  # the window of its last step
        try:
            steps["ref: dt GPT2Model (torch)"] = _gpt2_step(window)
        except ImportError:
            print("no transformers here: the GPT-2 reference DT is left out")

        # The machine's own tail: 0.1 ms of fixed work (spinning on the clock) in the same
        # rounds. Its p99 above 0.1 ms is time the process was not running (other processes,
        # interrupts), which every row's p99 carries as well.
        def spin() -> None:
            t0 = time.perf_counter_ns()
            while time.perf_counter_ns() - t0 < 100_000:
                pass

        steps["machine: 0.1 ms spin"] = spin
        # The model alone, on the adapter's current window: torch's call and ONNX Runtime's.
        for kind in ("bc", "dlstm", "dt"):
            for runtime in ("torch", "onnx"):
                suffix = " window" if kind == "dlstm" else ""
                ctrl = controllers[f"{kind}{suffix} ({runtime})"]
                i = (ctrl._t - 1) % ctrl.K
                if runtime == "onnx":
                    steps[f"model only: {kind} (onnx)"] = lambda c=ctrl, i=i: c._onnx_runs[i]()
                else:

                    def model_only(c=ctrl, i=i) -> None:
                        with torch.inference_mode():
                            c.model.act(*c._tensor_windows[i])

                    steps[f"model only: {kind} (torch)"] = model_only
        # Interleaved rounds: a slow phase of the machine slows every row. Within a round a row
        # runs back to back, so only its first step of a round (1 in 500) comes after another
        # model streamed its weights through the caches; that step's median is printed apart.
        ref_calls = max(ROUNDS, calls // 10)
        counts = {n: calls if n in controllers and "ref" not in n else ref_calls for n in steps}
        probes = {name: TailProbe(counts[name]) for name in steps}
        for r in range(ROUNDS):
            for name, step in steps.items():
                n, probe = counts[name], probes[name]
                for j in range(r * n // ROUNDS, (r + 1) * n // ROUNDS):
                    probe.call(j, step)
        ms = {name: probe.wall / 1e6 for name, probe in probes.items()}
        cold = {
            name: float(np.median([ms[name][r * counts[name] // ROUNDS] for r in range(ROUNDS)]))
            for name in steps
        }
        rows = _latency_report(ms, controllers, counts, probes, cold)
        _where_the_time_goes(ms, controllers)
    return rows


def _latency_report(
    ms: dict, controllers: dict, counts: dict, probes: dict, cold: dict
) -> list[Row]:
    refs = {"dt": "ref: dt GPT2Model (torch)", "dlstm": "ref: dlstm release (torch)"}
    head = ("measurement", "steps", "p50 ms", "p99 ms", "max ms", "target p99", "")
    lines = [(*head, "p50 / ref", "p99 / ref")]
    rows = []
    for name, values in ms.items():
        if name.startswith("model only"):
            continue
        p50, p99 = _percentiles(values)
        top = f"{values.max():.3f}"
        if name.startswith("machine"):
            lines.append((name, str(counts[name]), f"{p50:.3f}", f"{p99:.3f}", top, "", "", "", ""))
            continue
        kind = name.split()[0]
        target_key = "dlstm streaming" if "streaming" in name else kind
        target = P99_TARGETS_MS.get(target_key) if not name.startswith("ref") else None
        verdict = "" if target is None else ("ok" if p99 <= target else "OVER")
        ref = refs.get(kind)
        r50 = r99 = ""
        if ref in ms and ref != name and not name.startswith("ref"):
            q50, q99 = _percentiles(ms[ref])
            r50, r99 = f"{p50 / q50:.2f}", f"{p99 / q99:.2f}"
        lines.append(
            (name, str(counts[name]), f"{p50:.3f}", f"{p99:.3f}", top,
             "" if target is None else f"≤ {target:g}", verdict, r50, r99)
        )  # fmt: skip
        if not name.startswith("ref"):
            runtime = name[name.index("(") + 1 : -1]
            model = name[: name.index(" (")].replace(" window", "")  # the report's names
            LATENCY.append(
                {
                    "model": model,
                    "runtime": runtime,
                    "p50_ms": p50,
                    "p99_ms": p99,
                    "calls": counts[name],
                }
            )
        note = f"p99 {p99:.3f} max {top} ms"
        if target:
            note += f" (target ≤ {target:g}: {verdict})"
        rows.append(Row("learned step", name, "ms/step", Stat.of(values), note=note))
    widths = [max(len(line[i]) for line in lines) for i in range(len(lines[0]))]
    print("\nPer control step, batch 1, one thread, through the adapter (refs: same rounds):")
    for k, line in enumerate(lines):
        print("  ".join(c.ljust(w) if j == 0 else c.rjust(w) for j, (c, w) in
                        enumerate(zip(line, widths, strict=True))).rstrip())  # fmt: skip
        if k == 0:
            print("  ".join("-" * w for w in widths))
    for runtime in ("torch", "onnx"):
        dt, dlstm = (f"dt ({runtime})", f"dlstm window ({runtime})")
        ratio = np.median(ms[dt]) / np.median(ms[dlstm])
        print(f"DT/DLSTM per-step time ratio ({runtime}, p50): {ratio:.2f}")
    _tail_anatomy(probes, cold)
    return rows


def _tail_anatomy(probes: dict, cold: dict) -> None:
    """What each row's tail is made of (timing.TailProbe), and its step after other models."""
    print(
        "\nWhat the tail is made of (tail: the steps above p99; switched: an involuntary context"
        " switch in the step; off CPU: wall - this thread's CPU time; cold: the median first"
        " step of a round, after the other rows ran):"
    )
    head = ("measurement", "cpu p50", "cpu p99", "tail switched", "tail gc", "tail faults",
            "tail off CPU", "cold p50", "gc / faults / blocks a step")  # fmt: skip
    lines = [head]
    for name, probe in probes.items():
        if name.startswith("model only"):
            continue
        t = probe.summary()
        lines.append(
            (name, f"{t['cpu_p50']:.1f} µs", f"{t['cpu_p99']:.1f} µs",
             f"{t['tail_switched']:.0%}", f"{t['tail_gc']:.0%}", f"{t['tail_faults']:.0%}",
             f"{t['tail_off_cpu']:.1f} µs", f"{cold[name] * 1e3:.1f} µs",
             f"{t['collections']:.0f} ({t['gc_ms']:.1f} ms) / {t['faults_per_call']:.2g} / "
             f"{t['blocks_per_call']:.0f}")
        )  # fmt: skip
    widths = [max(len(line[i]) for line in lines) for i in range(len(head))]
    for k, line in enumerate(lines):
        print("  ".join(c.ljust(w) if j == 0 else c.rjust(w) for j, (c, w) in
                        enumerate(zip(line, widths, strict=True))).rstrip())  # fmt: skip
        if k == 0:
            print("  ".join("-" * w for w in widths))


def _where_the_time_goes(ms: dict, controllers: dict) -> None:
    """Adapter vs model, and op overhead vs FLOPs (batch 1 against batch 32 per window)."""
    import torch

    from ctrlbox.learned.export import OnnxPolicy

    print("\nWhere the time goes (p50):")
    x = np.array([[0.05, np.pi - 0.05, 0.1, -0.1]])
    for kind in ("bc", "dlstm", "dt"):
        suffix = " window" if kind == "dlstm" else ""
        for runtime in ("torch", "onnx"):
            # The model call timed inside each step (a wrapper around it), so that the adapter's
            # share is step minus call of the same step, not of two rows timed apart.
            ctrl = controllers[f"{kind}{suffix} ({runtime})"]
            inner: list[int] = []

            def timed(fn, inner=inner):
                def call(*args):
                    t0 = time.perf_counter_ns()
                    out = fn(*args)
                    inner.append(time.perf_counter_ns() - t0)
                    return out

                return call

            if runtime == "onnx":
                runs = ctrl._onnx_runs
                ctrl._onnx_runs = [timed(f) for f in runs]
            else:
                ctrl.model.act = timed(type(ctrl.model).act.__get__(ctrl.model))
            total = []
            for _ in range(300):
                t0 = time.perf_counter_ns()
                ctrl(x, np.zeros(1))
                total.append(time.perf_counter_ns() - t0)
            if runtime == "onnx":
                ctrl._onnx_runs = runs
            else:
                del ctrl.model.act  # back to the class's method
            step = np.median(total) / 1e3
            adapter = np.median(np.array(total) - np.array(inner)) / 1e3
            alone = np.median(ms[f"model only: {kind} ({runtime})"]) * 1e3
            print(
                f"  {kind:5s} {runtime:5s}: step {step:7.1f} µs = model call {step - adapter:7.1f}"
                f" µs + adapter {adapter:5.1f} µs (the call alone, in the rounds: {alone:7.1f} µs)"
            )
    for kind in ("bc", "dlstm", "dt"):
        suffix = " window" if kind == "dlstm" else ""
        ctrl = controllers[f"{kind}{suffix} (torch)"]
        onnx: OnnxPolicy = controllers[f"{kind}{suffix} (onnx)"]._onnx
        window = ctrl._windows[(ctrl._t - 1) % ctrl.K]
        flops = _flops(ctrl.model, ctrl.config, window)
        per_window = {}
        for batch in (1, 32):
            arrays = [np.ascontiguousarray(np.repeat(a, batch, axis=0)) for a in window]
            tensors = [torch.from_numpy(a) for a in arrays]
            feed = onnx.feed(*arrays)
            for runtime, fn in (
                ("torch", lambda t=tensors, m=ctrl.model: m.act(*t)),
                ("onnx", lambda f=feed, o=onnx: o.run(f)),
            ):
                with torch.inference_mode():
                    fn()
                    number = 20 if batch == 1 else 3
                    t0 = time.perf_counter_ns()
                    for _ in range(number):
                        fn()
                    per_window[(runtime, batch)] = (time.perf_counter_ns() - t0) / number / batch
        print(f"  {kind}: {flops / 1e6:.1f} MFLOP a step;", end="")
        for runtime in ("torch", "onnx"):
            one, many = per_window[(runtime, 1)], per_window[(runtime, 32)]
            print(
                f" {runtime} {one / 1e3:.0f} µs at batch 1 ({flops / one:.1f} GFLOP/s), "
                f"{many / 1e3:.0f} µs a window at batch 32 ({flops / many:.1f} GFLOP/s);",
                end="",
            )
        print()
    print(
        "  (batch 32 amortizes per-op and per-call overhead over 32 windows: where batch 1 is "
        "much slower a window, the time is overhead, not arithmetic)"
    )


def bench_learned(calls: int = CALLS, train_steps: int = TRAIN_STEPS) -> list[Row]:
    import torch

    from ctrlbox.learned.models import make_model
    from ctrlbox.learned.sampling import WindowSampler
    from ctrlbox.learned.train import PAPER_BATCH, keep_freed_memory, train_step

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    rows: list[Row] = []
    rows += bench_latency(calls)
    if train_steps > 0:  # training speed
        from bench_training import synthetic_dataset

        trajectories, norm = synthetic_dataset()  # the cost does not depend on the data
        keep_freed_memory()  # as `ctrlbox train` does on the CPU
        for kind in ("bc", "dlstm", "dt"):
            torch.manual_seed(0)
            model, config = make_model(kind)
            sampler = WindowSampler(trajectories, config.K, norm, 1500)
            opt = torch.optim.AdamW(model.parameters(), lr=3e-5, weight_decay=1e-4)
            sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
            model.train()
            seconds = []
            for _ in range(train_steps):
                batch = sampler.batch(PAPER_BATCH[kind])
                t0 = time.perf_counter()
                train_step(model, opt, sched, batch, 0.25)
                seconds.append(time.perf_counter() - t0)
            rate = 1.0 / np.array(seconds)
            rows.append(
                Row(
                    "training",
                    f"{kind} (batch {PAPER_BATCH[kind]})",
                    "steps/s",
                    Stat.of(rate),
                    note="fp32, one CPU thread, malloc keeps freed memory",
                )
            )
        rows += bench_training_precisions(trajectories, norm, max(train_steps, 3))
    torch.set_num_threads(threads)
    return rows


def bench_training_precisions(trajectories, norm, repeats: int) -> list[Row]:
    """Training steps of ctrlbox's models in fp32 and bf16, and of a GPT-2-based DT (the original
    code's construction on ``transformers.GPT2Model``), timed interleaved on the same batches;
    the ratios are per repeat against the fp32 step of the same model (the GPT-2 DT for DT)."""
    import torch

    from ctrlbox.learned.models import make_model
    from ctrlbox.learned.sampling import WindowSampler
    from ctrlbox.learned.train import PAPER_BATCH, bf16_supported, train_step

    has_bf16 = bf16_supported("cpu")
    rows: list[Row] = []

    def stepper(model, batch, precision="fp32"):
        opt = torch.optim.AdamW(model.parameters(), lr=3e-5, weight_decay=1e-4)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
        model.train()

        def body() -> tuple[int, int]:
            t0 = time.perf_counter_ns()
            train_step(model, opt, sched, batch, 0.25, "cpu", precision)
            return time.perf_counter_ns() - t0, 1

        return body

    for kind in ("bc", "dlstm", "dt"):
        torch.manual_seed(0)
        sampler = WindowSampler(trajectories, 20, norm, 1500)
        batch = sampler.batch(PAPER_BATCH[kind])
        bodies = {f"{kind} fp32": stepper(make_model(kind)[0], batch)}
        if has_bf16:
            bodies[f"{kind} bf16"] = stepper(make_model(kind)[0], batch, "bf16")
        reference = f"{kind} fp32"
        if kind == "dt":
            try:
                from gpt2_dt import GPT2DecisionTransformer

                bodies["dt GPT2Model fp32"] = stepper(GPT2DecisionTransformer(), batch)
                reference = "dt GPT2Model fp32"
            except ImportError:
                print("no transformers here: the GPT-2 reference DT is left out")
        ns = interleave(bodies, repeats)
        rows += time_rows(
            "training step",
            {k: v / 1e3 for k, v in ns.items()},  # ms a step in the µs column's place
            unit="ms/step",
            reference=reference,
        )
    if not has_bf16:
        print("this CPU has no AVX-512 bf16 or AMX: bf16 rows left out")
    return rows


if __name__ == "__main__":
    from timing import format_table

    print(format_table(bench_learned()))
