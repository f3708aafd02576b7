"""Learned policies behind the controller protocol: ``dt``, ``dlstm`` and ``bc``.

The adapter keeps, for each of B parallel episodes, the last K normalized observations, actions,
returns-to-go and timesteps, and asks the model for the action of the newest step. The
return-to-go starts at ``target_return`` and is decremented by each reward, as in the Decision
Transformer's evaluation. It maps what a controller sees to the policy's observation itself,
through the task (:meth:`ctrlbox.tasks.Task.observation`: a Furuta state estimate to
``[cos θ, sin θ, cos α, sin α, θ̇, α̇]``, a gym task's observation to itself), so learned and
classical controllers are interchangeable (``--handover lqr`` works, and so does ``--target hw``).
The task is the context's (``ctx.task``), else the checkpoint's; the checkpoint must have been
trained on it, with its observation size.

Per-step cost: the window lives in double-written ring buffers of 2K steps: step t is written at
positions t mod K and t mod K + K, so the last K steps are always the contiguous slice
``[t mod K + 1, t mod K + K + 1)``. A step writes one entry (twice) instead of shifting five
(B, K, ...) arrays, the normalized observation is computed straight into the buffer, and the K
possible windows (numpy views, torch tensors on the same memory, ONNX Runtime feeds) are built
once at :meth:`LearnedController.reset`. Unwritten positions are zeros with mask 0: the same left
padding the shifted window had.

``streaming=true`` (DLSTM only): the LSTM state is carried from step to step and each step feeds
only its new tokens (:meth:`ctrlbox.learned.models.dlstm.DecisionLSTM.stream_step`); ``reset``
starts every episode from zero state.

Real time: the warm-up at construction times its steps (wall time ``startup_step_us``, compute
``startup_compute_us``: the CPU time where less). Before a real-time run (``--target hw``,
``--realtime``) :meth:`LearnedController.fit_period` compares their p99 with the control period:
a DLSTM left on ``streaming=auto`` whose window step is too slow switches to its streaming step,
saying so in one line; a step that computes in time but is slowed by a busy machine runs, saying
so; a step whose compute does not fit is refused, naming the fixes.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass
from math import cos, sin
from typing import Any, ClassVar

import numpy as np

import ctrlbox.values as values
from ctrlbox.controllers.base import (
    ControlContext,
    ControllerBase,
    ControllerError,
)
from ctrlbox.learned.choices import PRECISIONS
from ctrlbox.tasks import get_task
from ctrlbox.tasks.furuta import observation as furuta_observation

WARMUP_STEPS = 2  # untimed: a model's first calls pay for its lazy set-up
TIMED_STEPS = 30  # then timed, for fit_period's p99 (a window DLSTM: ~2 ms each, here)


@dataclass(frozen=True)
class LearnedOptions(values.Checked):
    """Options of the learned controllers.

    checkpoint : folder written by ``ctrlbox train``, or ``pretrained:NAME`` (``ctrlbox
        pretrained`` lists them); empty: the shipped policy of the task, if there is one.
    target_return : the return the policy is conditioned on; 0 means the checkpoint's default (the
        best return in its training dataset).
    runtime : ``torch``, or ``onnx`` (ONNX Runtime, from ``ctrlbox export --onnx``; one call a
        step for the whole batch).
    onnx_path : the exported model for ``runtime=onnx``; default ``<checkpoint>/policy.onnx``,
        and for a shipped policy ``~/.cache/ctrlbox/onnx/NAME-SHA.onnx``
        (:func:`ctrlbox.learned.pretrained.onnx_cache_path`; ``ctrlbox export --checkpoint
        pretrained:NAME --onnx PATH`` writes it), never a file in the installed package.
    threads : torch intra-op threads for this process; 0 leaves torch's setting alone. The
        default 1 gives the steadiest per-step latency: with torch's pool of one thread a core, a
        step waits for the slowest thread, and on a busy machine (2 cores, two trainings) the p99
        of a DLSTM step was 144 ms against 7 ms on one thread.
    zero_action_inputs : a diagnostic: the model is shown zeros instead of its past actions, which
        measures how much a DT or DLSTM copies its own previous commands (BC reads no actions).
    streaming : DLSTM only: carry the LSTM state (h, c) from step to step and feed one
        (R̂, s, a) triple a step, instead of the paper's window of K steps run from zero state at
        every step. Equal to the window on an episode's first K steps; a model trained on K-step
        windows has seen no longer history (train it with ``--model-option train_sequence=N``).
        ``auto`` (the default): streaming for a DLSTM trained on sequences longer than K
        (``train_sequence``), the window otherwise. A DLSTM trained on K-step windows, run
        streaming, lost 2 of 30 swing-up episodes on one seed of three (README, "Shipped
        policies"): its longer memory is outside what it was trained on. ``false`` is the
        paper's window.
        With ``runtime=onnx`` the step runs in ONNX Runtime from a graph made of the loaded
        weights when the controller is built (no export file needed; ``onnx_path`` unused).
    precision : ``fp32``, or ``bf16`` (torch, CPUs with AMX or AVX-512 bf16): matrix products in
        bf16 under ``torch.autocast``, a DLSTM's LSTM weights cast to bf16 once. For fast batched
        evaluation: a window DLSTM is bound by its arithmetic (46 MFLOP a step), and bf16 on AMX
        runs it about 4x faster at batch 30; actions move by bf16's rounding (~0.5 %).
    """

    checkpoint: str = ""
    target_return: float = 0.0
    runtime: str = values.field("torch", choices=("torch", "onnx"))
    onnx_path: str = ""
    threads: int = values.field(1, 0, 1024)
    zero_action_inputs: bool = False
    streaming: bool | None = None  # None (auto): streaming for a correct DLSTM, else the window
    precision: str = values.field("fp32", choices=PRECISIONS)

    def __post_init__(self) -> None:
        value = self.streaming
        if isinstance(value, str):  # -o streaming=true|false|auto
            words = {**values.BOOL_WORDS, "auto": None}
            if value.lower() not in words:
                raise ValueError(f"streaming must be true, false or auto, got {value!r}")
            object.__setattr__(self, "streaming", words[value.lower()])
        super().__post_init__()


class StreamingStep:
    """The streaming step (``-o streaming=true``, DLSTM only): the LSTM state (h, c) carried from
    step to step, one (R̂, s, a) triple fed a step, in torch or in ONNX Runtime (graphs made of the
    loaded weights at the first reset, run through IO bindings on the buffers made at each reset).
    Mixed into :class:`LearnedController`, whose attributes it reads (``model``, ``config``,
    ``options``, ``_return_to_go``, ``_t``, ``_inference``): ``_check_streaming`` at
    construction, ``_reset_stream`` at reset, ``_stream`` a step."""

    def _check_streaming(self, opts) -> None:
        """Refuse ``streaming=true`` where there is no LSTM state to carry, with the reason."""
        if self.kind != "dlstm":
            raise ControllerError(
                f"streaming=true is a Decision LSTM mode (its LSTM state carried from step to "
                f"step); {self.name} has no recurrent state: use the dlstm controller or drop it"
            )
        if getattr(self.config, "compat", "paper") == "release":
            raise ControllerError(
                "streaming=true: this checkpoint is the released DLSTM (compat=release), whose "
                "LSTM recurs across the batch, not over time: it has no state to carry"
            )

    def _reset_stream(self, B: int, S: int) -> None:
        """Zero state and the step's buffers for B episodes of S-dimensional observations."""
        torch = self._torch
        self._stream_state = np.zeros((B, S), np.float32)
        self._stream_rtg = np.zeros((B, 1), np.float32)
        self._stream_t = np.zeros(B, np.int64)
        self._stream_tensors = tuple(
            torch.from_numpy(a) for a in (self._stream_rtg, self._stream_state, self._stream_t)
        )
        self._prev_action = None  # a_{t-1}, fed at step t; None: the episode's first step
        self._hc = None  # zero state
        self._stream_bound = None
        if self.options.runtime == "onnx":
            if self._stream_onnx is None or self._stream_onnx.batch != B:
                from ctrlbox.learned.export import ExportError, StreamingOnnx

                try:
                    self._stream_onnx = StreamingOnnx(self.model, B)
                except ExportError as exc:
                    raise ControllerError(str(exc)) from exc
            # Bound to this reset's buffers: a step writes its inputs there and runs.
            self._stream_bound = self._stream_onnx.bind(
                self._stream_rtg,
                self._stream_state,
                self._stream_t,
                zero_action_inputs=self.options.zero_action_inputs,
            )

    def _stream(self, obs: np.ndarray) -> np.ndarray:
        self._stream_state[...] = obs
        self._stream_rtg[:, 0] = self._return_to_go
        self._stream_t[:] = self._t
        bound = self._stream_bound
        if bound is not None:  # ONNX Runtime, the episode's first step included
            action = bound.step()
            self._hc = bound.state()  # numpy views of the carried state
            self._prev_action = action
            return action
        torch = self._torch
        with self._inference():
            rtg, state, t = self._stream_tensors
            action, self._hc = self.model.stream_step(rtg, state, t, self._prev_action, self._hc)
            prev = action
            if self.options.zero_action_inputs:
                prev = torch.zeros_like(action)
            self._prev_action = prev
        return action.float().numpy()


class LearnedController(StreamingStep, ControllerBase):
    """A trained DT / DLSTM / BC policy (see the module docstring)."""

    name: ClassVar[str] = "learned"
    kind: ClassVar[str] = ""
    Options: ClassVar[type] = LearnedOptions
    tasks: ClassVar[tuple[str, ...] | None] = None  # any: the checkpoint names its task

    def __init__(self, ctx: ControlContext, **options: object) -> None:
        super().__init__(ctx, **options)
        import torch

        from ctrlbox.learned.checkpoint import CheckpointError, checkpoint_info, load_checkpoint
        from ctrlbox.learned.sampling import Normalization

        opts: LearnedOptions = self.options
        checkpoint = self._checkpoint_folder(opts.checkpoint, ctx.task)
        try:
            task = get_task(ctx.task or checkpoint_info(checkpoint)["meta"]["task"])
            model, config, meta = load_checkpoint(
                checkpoint,
                expect_kind=self.kind,
                expect_task=task.name,
                expect_obs_dim=task.obs_dim,
            )
        except (CheckpointError, ValueError, KeyError) as exc:
            raise ControllerError(str(exc)) from exc
        self.task = task
        if opts.threads > 0:
            torch.set_num_threads(opts.threads)
        self.model = model.eval()
        self.config, self.meta = config, meta
        self.norm = Normalization.from_json(meta)
        self.K = int(config.K)
        self.max_ep_len = int(getattr(config, "max_ep_len", 1 << 30))
        self.target_return = opts.target_return or float(meta.get("target_return", 0.0))
        self._torch = torch
        self._onnx = None
        self._stream_onnx = None  # the streaming step in ONNX Runtime, made at reset
        if opts.streaming:
            self._check_streaming(opts)
        self.streaming = bool(opts.streaming)
        if opts.streaming is None:  # auto: streaming where the model was trained for it
            correct = getattr(self.config, "compat", "paper") != "release"
            long_sequences = int(getattr(self.config, "train_sequence", 0) or 0) > self.K
            self.streaming = self.kind == "dlstm" and correct and long_sequences
        self._bf16 = opts.precision == "bf16"
        if self._bf16:
            self._check_bf16(opts)
            if hasattr(self.model, "lstm"):  # cast once: autocast would cast it every call
                self.model.lstm.to(torch.bfloat16)
        if opts.runtime == "onnx" and not self.streaming:
            from pathlib import Path

            from ctrlbox.learned.export import OnnxPolicy
            from ctrlbox.learned.pretrained import PREFIX, onnx_cache_path

            sha = checkpoint_info(checkpoint)["weights_sha256"]
            source = checkpoint if self._shipped is None else PREFIX + self._shipped
            if opts.onnx_path:
                path = opts.onnx_path
            elif self._shipped is not None:  # the user's cache: never the installed package
                path = str(onnx_cache_path(self._shipped, sha))
            else:
                path = str(Path(checkpoint) / "policy.onnx")
            if not Path(path).exists():
                where = (  # a shipped policy's export goes to the user's cache, found there
                    "; -o runtime=onnx finds it there, or point -o onnx_path=FILE at one elsewhere"
                    if self._shipped is not None and not opts.onnx_path
                    else ""
                )
                raise ControllerError(
                    f"no ONNX model at {path}: export one with "
                    f"`ctrlbox export --checkpoint {source} --onnx {path}`{where}"
                )
            self._onnx = OnnxPolicy(path)
            if self._onnx.weights_sha256 != sha:
                raise ControllerError(
                    f"{path} was exported from other weights than {source} holds now "
                    f"(trained further?): export it again with "
                    f"`ctrlbox export --checkpoint {source} --onnx {path} --force`"
                )
        self.reset(1)
        self._warm_up()

    def _warm_up(self) -> None:
        """Two steps at rest, then ``TIMED_STEPS`` timed ones (``startup_step_us``, and their
        compute ``startup_compute_us``), then a fresh reset: a model's first call pays for its
        lazy set-up (the window DLSTM's 7.5 ms against 1.9 ms later, measured here), which on a
        real-time target would miss the first deadline and leave states to catch up on."""
        x = np.zeros((1, self.task.state_dim))
        for _ in range(WARMUP_STEPS):
            self(x)
        self.startup_step_us, self.startup_compute_us = self._time_steps(x, TIMED_STEPS)
        self.reset(1)

    def _time_steps(self, x: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The wall time and the compute of ``n`` steps on ``x``, µs (the episode is left where
        they end).

        A step's compute is its wall time, or this process's CPU time over it where that is less:
        the time a busy machine gave to other processes is not the policy's (on two loaded cores
        the shipped DLSTM's streaming step took 0.33 ms of CPU at p50, 1.0 ms at p99, against
        6.3 ms of wall time at p99). With torch on several threads the CPU time adds up, and
        the wall time counts.
        """
        wall, cpu = time.perf_counter_ns, time.process_time_ns
        walls, computes = np.empty(n), np.empty(n)
        for i in range(n):
            w0, c0 = wall(), cpu()
            self(x)
            w, c = wall() - w0, cpu() - c0
            walls[i], computes[i] = w / 1e3, min(w, c) / 1e3
        return walls, computes

    def _startup_p99_us(self, period_us: float) -> tuple[float, float]:
        """p99 of the wall time and of the compute of a step at the start: the warm-up's, or
        where over ``period_us`` the smaller of it and a second measurement's (one stall of a
        busy machine is not the policy's speed)."""
        walls, computes = self.startup_step_us, self.startup_compute_us
        wall, compute = float(np.percentile(walls, 99)), float(np.percentile(computes, 99))
        if wall > period_us:
            x = np.zeros((1, self.task.state_dim))
            walls, computes = self._time_steps(x, TIMED_STEPS)
            self.reset(1)
            wall = min(wall, float(np.percentile(walls, 99)))
            compute = min(compute, float(np.percentile(computes, 99)))
        return wall, compute

    def fit_period(self, dt: float) -> str | None:
        """Fit a real-time control period of ``dt`` s, before the run (see the module docstring).

        On the warm-up's p99: a step whose wall time fits returns None. Otherwise a DLSTM left on
        ``streaming=auto`` switches to its streaming step; a step whose compute fits but whose
        wall time does not (a busy machine) runs; either returns the line that says so. A step
        whose compute itself does not fit raises ControllerError naming the fixes.
        """
        period_us = dt * 1e6
        wall, compute = self._startup_p99_us(period_us)
        if wall <= period_us:
            return None
        over = f"over the {dt * 1e3:g} ms period of a real-time run"
        step = f"{self.name}'s {'streaming' if self.streaming else 'window'} step"
        took = f"{step} took p99 {wall / 1e3:.1f} ms at the start ({compute / 1e3:.1f} ms "
        took += f"computing), {over}"
        fixes = "-o runtime=onnx (ONNX Runtime), -o threads=1 or fewer background jobs"
        can_stream = (
            self.kind == "dlstm"
            and not self.streaming
            and getattr(self.config, "compat", "paper") != "release"
        )
        if can_stream and self.options.streaming is None:  # auto: the fast path, said
            self.streaming = True
            self.reset(1)
            self._warm_up()
            fast_wall, fast = self._startup_p99_us(period_us)
            if fast > period_us:
                raise ControllerError(
                    f"{took}, and its streaming step computes for p99 {fast / 1e3:.1f} ms: it "
                    f"would fall behind the rig; try {fixes}"
                )
            busy = (
                f"; the machine is busy (p99 {fast_wall / 1e3:.1f} ms of wall time): expect "
                "late steps, which the summary counts"
                if fast_wall > period_us
                else ""
            )
            return (
                f"note: {took}: running its streaming step instead (p99 {fast / 1e3:.1f} ms "
                f"computing, as -o streaming=true; -o streaming=false refuses instead){busy}"
            )
        if can_stream:
            fixes = f"-o streaming=true (DLSTM's streaming step), {fixes}"
        if compute > period_us:
            raise ControllerError(f"{took}: it would fall behind the rig; try {fixes}")
        return (
            f"note: {took}: the machine is busy, expect late steps (the summary counts them); "
            f"fewer background jobs help, or {fixes.removesuffix(' or fewer background jobs')}"
        )

    def _checkpoint_folder(self, ref: str, task: str | None) -> str:
        """The folder of ``ref``: a path, ``pretrained:NAME``, or (empty) the shipped policy of
        ``task`` for this model, which is said on stderr."""
        from ctrlbox.learned.pretrained import PREFIX, PretrainedError, default_for, resolve

        self._shipped: str | None = None  # NAME of pretrained:NAME
        if not ref:
            try:
                ref = (default_for(task, self.kind) if task else None) or ""
            except PretrainedError as exc:  # a damaged index of the shipped set
                raise ControllerError(str(exc)) from exc
            if not ref:
                raise ControllerError(
                    f"controller {self.name!r} needs a checkpoint: --checkpoint PATH, or "
                    "pretrained:NAME of a shipped one (`ctrlbox pretrained` lists them)"
                )
            from ctrlbox.console import err_console

            err_console.print(f"note: no --checkpoint given: running the shipped {ref}")
        if ref.startswith(PREFIX):
            try:
                folder = resolve(ref)  # its files checked against the index's SHA-256
            except PretrainedError as exc:
                raise ControllerError(str(exc)) from exc
            self._shipped = ref.removeprefix(PREFIX)
            return str(folder)
        return ref

    def _check_bf16(self, opts: LearnedOptions) -> None:
        from ctrlbox.learned.train import bf16_supported

        if opts.runtime != "torch":
            raise ControllerError("precision=bf16 runs on torch: drop -o runtime=onnx")
        if not bf16_supported("cpu"):
            raise ControllerError(
                "precision=bf16: this CPU has neither AMX nor AVX-512 bf16, where bf16 is "
                "emulated and slower than fp32: drop -o precision=bf16"
            )

    def reset(self, batch_size: int = 1) -> None:
        B, K = batch_size, self.K
        S, A = self.norm.state_mean.shape[0], self.task.act_dim
        torch = self._torch
        self._B, self._t = B, 0
        self._return_to_go = np.full(B, self.target_return / self.norm.return_scale, np.float32)
        # Furuta tasks: the observation computed straight into a preallocated buffer, as
        # ctrlbox.tasks.furuta.observation computes it (float64 cos/sin, then float32); other tasks
        # through the task. A Furuta task names that function as its ``observe``.
        self._furuta_obs = S == 6 and self.task.observe in (None, furuta_observation)
        self._obs64 = np.empty((B, S), np.float64)
        self._obs = np.empty((B, S), np.float32)
        if self.streaming:
            self._reset_stream(B, S)
            return
        # Double-written ring buffers (module docstring): the window is [i + 1, i + 1 + K).
        self._ring_states = np.zeros((B, 2 * K, S), dtype=np.float32)
        self._ring_actions = np.zeros((B, 2 * K, A), dtype=np.float32)
        self._ring_rtg = np.zeros((B, 2 * K, 1), dtype=np.float32)
        self._ring_timesteps = np.zeros((B, 2 * K), dtype=np.int64)
        self._ring_mask = np.zeros((B, 2 * K), dtype=np.float32)
        actions = self._ring_actions
        if self.options.zero_action_inputs:
            actions = np.zeros_like(self._ring_actions)
        self._rings = (
            self._ring_states,
            self._ring_actions,
            self._ring_rtg,
            self._ring_timesteps,
            self._ring_mask,
        )
        buffers = (self._ring_states, actions, *self._rings[2:])  # what the model is shown
        self._windows = [tuple(b[:, i + 1 : i + 1 + K] for b in buffers) for i in range(K)]
        if self._onnx is not None:
            feeds = [self._onnx.feed(*w) for w in self._windows]
            if B == 1:  # batch-1 windows are contiguous: bound once, run without conversions
                self._onnx_runs = [self._onnx.binding(f) for f in feeds]
            else:  # strided windows: ONNX Runtime copies them into its own tensors each call
                self._onnx_runs = [lambda f=f: self._onnx.run(f) for f in feeds]
        else:
            whole = [torch.from_numpy(b) for b in buffers]  # the same memory, made once
            self._tensor_windows = [tuple(b[:, i + 1 : i + 1 + K] for b in whole) for i in range(K)]

    def __call__(self, x: np.ndarray, reward: np.ndarray | None = None) -> np.ndarray:
        if not (type(x) is np.ndarray and x.ndim == 2 and x.shape[1] == self.task.state_dim):
            # The loop's states are (B, S) float arrays already; other input goes through the
            # task's check, which converts it or says what shape it wants.
            try:
                x = self.task.check_input(x)
            except ValueError as exc:
                raise ControllerError(f"{self.name}: {exc}") from exc
        if x.shape[0] != self._B:
            raise ControllerError(f"{self.name} was reset for {self._B} episodes, got {x.shape[0]}")
        if reward is not None and self._t > 0:
            self._return_to_go -= np.asarray(reward, dtype=np.float32) / self.norm.return_scale
        obs = self._observation(x)  # (B, S) float32, normalized
        action = self._stream(obs) if self.streaming else self._window_step(obs)
        self._t += 1
        return (action[:, 0] if action.shape[1] == 1 else action).astype(float)

    def _observation(self, x: np.ndarray) -> np.ndarray:
        """The normalized observation (B, S) float32, in a buffer reused every step."""
        if self._furuta_obs and self._B == 1:
            # One episode: math's cos/sin on four floats (libm, as numpy's float64 cos/sin here)
            # cost 2 µs against 9 µs for six numpy calls on one-element views.
            th, al, th_dot, al_dot = x[0].tolist()
            self._obs[0] = (cos(th), sin(th), cos(al), sin(al), th_dot, al_dot)
        elif self._furuta_obs:
            o = self._obs64
            np.cos(x[:, 0], out=o[:, 0])
            np.sin(x[:, 0], out=o[:, 1])
            np.cos(x[:, 1], out=o[:, 2])
            np.sin(x[:, 1], out=o[:, 3])
            o[:, 4:6] = x[:, 2:4]
            self._obs[...] = o  # float32, as the task's observation
        else:
            self._obs[...] = self.task.observation(x)
        np.subtract(self._obs, self.norm.state_mean, out=self._obs)
        np.divide(self._obs, self.norm.state_std, out=self._obs)
        return self._obs

    def _window(self, which: int) -> np.ndarray:
        """The window of the last step of ring ``which`` (0 states, 1 actions, 2 returns-to-go,
        3 timesteps, 4 mask): (B, K, ...), oldest first, a view."""
        i = (self._t - 1) % self.K
        return self._rings[which][:, i + 1 : i + 1 + self.K]

    # The window as the shifted arrays the adapter kept before its ring buffers showed it.
    _states = property(lambda self: self._window(0))
    _actions = property(lambda self: self._window(1))
    _rtg = property(lambda self: self._window(2))
    _timesteps = property(lambda self: self._window(3))
    _mask = property(lambda self: self._window(4))

    def _inference(self) -> Any:
        """torch's inference mode, under bf16 autocast with ``precision=bf16`` (an autocast
        context costs microseconds: fp32 steps go without one)."""
        torch = self._torch
        if not self._bf16:
            return torch.inference_mode()
        stack = contextlib.ExitStack()
        stack.enter_context(torch.inference_mode())
        stack.enter_context(torch.autocast("cpu", dtype=torch.bfloat16))
        return stack

    def _window_step(self, obs: np.ndarray) -> np.ndarray:
        K, t = self.K, self._t
        i = t % K
        both = slice(i, None, K)  # positions i and i + K
        self._ring_states[:, both] = obs[:, None]
        if self.kind != "bc":  # BC reads the states and the mask only
            self._ring_actions[:, both] = 0.0  # unknown yet: the model predicts it from the state
            self._ring_rtg[:, both, 0] = self._return_to_go[:, None]
            self._ring_timesteps[:, both] = min(t, self.max_ep_len - 1)
        if t < K:  # afterwards every position is a real step
            self._ring_mask[:, both] = 1.0
        # Window i is [i + 1, i + 1 + K): it ends at position i + K, just written.
        if self._onnx is not None:
            action = self._onnx_runs[i]()
        else:
            window = self._tensor_windows[i]
            if self._B > 1:
                # A window of a batch is strided (each episode's slice of its own ring): a copy
                # to contiguous memory costs little next to the model, and gives the kernels the
                # layout of a shifted window, hence bit-identical actions.
                window = tuple(t.contiguous() for t in window)
            with self._inference():
                # WindowPolicy.act, called straight into the model: the step enters the model's
                # file once (docs/architecture.md, "One control step").
                action = self.model.predict(*window, True)[:, -1].float().numpy()
        if self.kind != "bc":
            self._ring_actions[:, both] = action[:, None]
        return action


class DTController(LearnedController):
    """Decision Transformer policy (GPT-2 over (R̂, s, a) tokens) from a checkpoint."""

    name: ClassVar[str] = "dt"
    kind: ClassVar[str] = "dt"


class DLSTMController(LearnedController):
    """Decision LSTM policy (the same tokens through an LSTM) from a checkpoint."""

    name: ClassVar[str] = "dlstm"
    kind: ClassVar[str] = "dlstm"


class BCController(LearnedController):
    """Behaviour cloning policy (MLP over K stacked states) from a checkpoint."""

    name: ClassVar[str] = "bc"
    kind: ClassVar[str] = "bc"
