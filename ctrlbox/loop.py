"""The control loop, the one for every target and task: act → step (write, read, estimate) → reward
and box → record.

The Furuta tasks run on the ``sim`` and ``hw`` targets; the gym tasks on the ``gymnasium`` target
(:mod:`ctrlbox.targets.gym`), whose environments give the reward and the end of an episode.

It runs at a fixed period, as fast as possible or paced in real time (by its own clock, or by the
target's samples on hardware), measures per-step compute latency and deadline misses, and commands
zero volts on every exit path: normal end, exception and Ctrl-C.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ctrlbox.controllers.base import Controller
from ctrlbox.results import EpisodeResult, RunResult
from ctrlbox.targets.base import Target, TargetError
from ctrlbox.tasks.task import Task

SPIN_NS = 300_000  # in real time, spin (not sleep) for the last 0.3 ms before each tick


def sleep_until(deadline_ns: float, clock: Callable[[], int] = time.perf_counter_ns) -> None:
    """Wait until ``clock()`` reaches ``deadline_ns``: sleep, then spin the last ``SPIN_NS``
    (``time.sleep`` alone overshoots by up to a scheduler tick)."""
    delay = deadline_ns - clock()
    if delay > SPIN_NS:
        time.sleep((delay - SPIN_NS) / 1e9)
    while clock() < deadline_ns:
        pass


# What a run may hold in memory: the episodes' arrays (about 120 bytes a step: states, estimates,
# commands, rewards, timing) for every episode at once, since the run returns them all. Above
# this a run is refused before it starts, instead of failing in numpy after minutes or a swap
# storm. 2 GiB is ~18 million steps: 12000 episodes of the 6 s tasks, or 20 hours in one episode.
MAX_RUN_BYTES = 2 << 30
# (A sensor model's measured angles, 16 bytes a step more, are left out of the budget.)
BYTES_PER_STEP = 8 * (4 + 4 + 1 + 1 + 1 + 1 + 1 + 1)  # states, estimates, 6 per-step series


def check_size(episodes: int, batch_size: int, horizon: int, dt: float = 0.004) -> None:
    """Raise ValueError when ``episodes`` of ``horizon`` steps would not fit the run's budget.

    The message gives the limit, so a user can size the run (fewer episodes, a shorter
    ``--duration``, or several runs).
    """
    steps = episodes * (horizon + 1)
    if steps * BYTES_PER_STEP > MAX_RUN_BYTES:
        limit = MAX_RUN_BYTES // BYTES_PER_STEP
        fits = limit // (horizon + 1)
        advice = (
            f"at most {fits:,} episodes of this length"
            if fits
            else f"an episode holds at most {limit - 1:,} steps ({limit * dt:,.0f} s here)"
        )
        raise ValueError(
            f"{episodes:,} episode(s) of {horizon:,} steps do not fit in one run's memory "
            f"({MAX_RUN_BYTES >> 30} GiB, {limit:,} steps): {advice}; lower --episodes or "
            "--duration, or split the experiment into several runs"
        )


# A real-time run (a rig, --realtime) whose compute takes longer than the control period on more
# than this share of its steps is not keeping up: the summary warns, naming the fixes.
OVERRUN_WARN_SHARE = 0.01


def overrun_share(result: RunResult) -> float:
    """The share of the run's steps whose compute (``latency_us``) exceeded the period."""
    total = sum(len(e.latency_us) for e in result.episodes)
    over = sum(int(np.count_nonzero(e.latency_us > e.dt * 1e6)) for e in result.episodes)
    return over / total if total else 0.0


WRAPPED = ("swingup", "stabilizer", "first", "second")  # HandoverSupervisor, TimedHandover


def _parts(controller: object) -> list[object]:
    """``controller`` and the controllers it wraps (handover, takeover)."""
    out, todo = [], [controller]
    while todo:
        c = todo.pop()
        out.append(c)
        todo += [getattr(c, a) for a in WRAPPED if hasattr(c, a)]
    return out


def speed_advice(controller: object | None) -> str:
    """What makes a step of ``controller`` faster, for a message: DLSTM's streaming step, ONNX
    Runtime for a learned policy, otherwise fewer threads or fewer background jobs."""
    fixes = []
    for c in _parts(controller) if controller is not None else []:
        kind = getattr(c, "kind", "")
        if kind == "dlstm" and not getattr(c, "streaming", True):
            fixes.append("-o streaming=true (DLSTM's streaming step)")
        if kind and getattr(getattr(c, "options", None), "runtime", "") == "torch":
            fixes.append("-o runtime=onnx (ONNX Runtime)")
    fixes.append("fewer threads (-o threads=1 for a learned policy) or fewer background jobs")
    return ", ".join(dict.fromkeys(fixes))


def overrun_warning(result: RunResult, controller: object | None = None) -> str | None:
    """One line when a real-time run's compute exceeded the period on over 1 % of its steps."""
    share = overrun_share(result)
    if not result.paced or share <= OVERRUN_WARN_SHARE or not result.episodes:
        return None
    period_ms = result.episodes[0].dt * 1e3
    return (
        f"{share:.1%} of the steps computed longer than the {period_ms:g} ms period (over "
        f"{OVERRUN_WARN_SHARE:.0%}): the loop did not keep up with real time; try "
        f"{speed_advice(controller)}"
    )


def fit_realtime(controller: object, dt: float) -> list[str]:
    """Make ``controller`` (and those it wraps) fit a real-time period of ``dt`` s before a run.

    A controller that measured its step at construction (a learned policy's warm-up) offers
    ``fit_period(dt)``: it switches to a fast path and returns the line that says so, or raises
    ControllerError naming the fix. The lines to print are returned.
    """
    notes = []
    for c in _parts(controller):
        fit = getattr(c, "fit_period", None)
        if callable(fit):
            note = fit(dt)
            if note:
                notes.append(note)
    return notes


@dataclass(frozen=True)
class LoopConfig:
    """How the loop runs.

    episodes : number of episodes.
    batch_size : episodes simulated in parallel (1 on hardware).
    seed : seed of the start-state distribution.
    realtime : pace steps by the wall clock at the control period (ignored for paced targets).
    horizon : steps per episode; None means the task's.
    """

    episodes: int = 1
    batch_size: int = 1
    seed: int | None = 0
    realtime: bool = False
    horizon: int | None = None


def run(
    target: Target,
    controller: Controller,
    task: Task,
    config: LoopConfig | None = None,
    on_episode: Callable[[int, EpisodeResult], None] | None = None,
    controller_name: str | None = None,
) -> RunResult:
    """Run ``config.episodes`` episodes of ``controller`` on ``target`` for ``task``.

    ``on_episode(index, episode)`` is called after each episode (recording, progress). Ctrl-C ends
    the run early: the motor is stopped and the episodes so far (the current one truncated) are
    returned with ``stop_reason = "interrupted"``; a :class:`TargetError` (safety stop, lost link)
    does the same with ``stop_reason = "target stopped: <why>"`` and the episode terminated. Any
    other exception stops the motor and propagates.
    """
    cfg = config or LoopConfig()
    if cfg.episodes < 1 or cfg.batch_size < 1:
        raise ValueError("episodes and batch_size must be >= 1")
    if task.reward is None and not callable(getattr(target, "reward", None)):
        raise ValueError(
            f"task {task.name!r} is a gymnasium environment: run it on the gymnasium target, "
            f"not {target.name!r}"
        )
    horizon = cfg.horizon or task.horizon
    if task.is_gym:  # its environment's time limit ends an episode there
        horizon = min(horizon, task.horizon)
    check_size(cfg.episodes, min(cfg.batch_size, cfg.episodes), horizon, task.dt)
    starts = task.starts(cfg.seed, cfg.episodes)
    result = RunResult(
        controller=controller_name or getattr(controller, "name", type(controller).__name__),
        task=task.name,
        target=target.name,
        episodes=[],
        seed=cfg.seed,
        batch_size=cfg.batch_size,
        paced=cfg.realtime or target.paced,
    )
    # A real-time run freezes the objects that exist now (the models, the libraries: ~180,000
    # with a learned policy and the hw target loaded) out of the garbage collector's reach: a
    # full collection over them took 284 ms on the loaded 2-core VM, 70 periods; frozen, 1 µs.
    # Objects the run makes are collected as usual. Unfrozen on every exit path.
    freeze = result.paced
    if freeze:
        gc.freeze()
    try:
        for first in range(0, cfg.episodes, cfg.batch_size):
            batch = starts[first : first + cfg.batch_size]
            episodes, misses, stop = _run_batch(target, controller, batch, horizon, task, cfg)
            result.deadline_misses += misses
            for k, ep in enumerate(episodes):
                result.episodes.append(ep)
                if on_episode is not None:
                    on_episode(first + k, ep)
            if stop is not None:
                result.stop_reason = stop
                break
    finally:
        target.stop()
        if freeze:
            gc.unfreeze()
        stats = getattr(target, "stats", None)
        if callable(stats):
            result.target_stats = stats()
        result.controller_stats = controller_stats(controller)
    return result


def simulate(
    controller: Controller,
    task: Task,
    episodes: int,
    seed: int | None = 0,
    batch_size: int | None = None,
    horizon: int | None = None,
    on_episode: Callable[[int, EpisodeResult], None] | None = None,
    controller_name: str | None = None,
    model: object | None = None,
) -> RunResult:
    """``episodes`` episodes of ``controller`` on ``task``'s simulated target, ``batch_size`` at a
    time (default: all at once): a gym task's environments, or the Furuta ``model`` (default: the
    paper's plant) on the ``sim`` target. :func:`run` runs them; the target is closed after."""
    from ctrlbox.targets import simulated_target

    target = simulated_target(task, model)
    config = LoopConfig(
        episodes=episodes,
        batch_size=min(batch_size or episodes, episodes),
        seed=seed,
        horizon=horizon,
    )
    try:
        return run(target, controller, task, config, on_episode, controller_name)
    finally:
        target.close()


def controller_stats(controller: object) -> dict | None:
    """What ``controller`` and those it wraps counted (their ``stats()``, merged), or None.

    Each key names its controller (``mpc_fallbacks``), so a handover's two parts do not clash;
    a count is an int, a timing a ``{p50, p99, max}`` dict.
    """
    merged: dict = {}
    for part in _parts(controller):
        stats = getattr(part, "stats", None)
        if callable(stats):
            merged.update(stats())
    return merged or None


def _run_batch(
    target: Target,
    controller: Controller,
    x0: np.ndarray,
    horizon: int,
    task: Task,
    cfg: LoopConfig,
) -> tuple[list[EpisodeResult], int, str | None]:
    n, width = x0.shape[0], task.state_dim
    # A gym task's environment rewards and ends its episodes: its target says how (GymTarget).
    dt = task.dt
    reward = task.reward or target.reward
    out_of_bounds = task.terminated or target.terminated
    # np.full, not np.zeros: zeros are mapped lazily, and a long run would then take its memory
    # page by page while it runs (and fail late, or pause a real-time step for a page fault).
    states = np.full((n, horizon + 1, width), 0.0)
    estimates = np.full((n, horizon, width), 0.0)
    actions = np.full((n, horizon), 0.0)
    applied = np.full((n, horizon), 0.0)
    rewards = np.full((n, horizon), 0.0)
    modes = np.full((n, horizon), 0, dtype=np.int64)
    latency = np.full(horizon, 0.0)
    period = np.full(horizon, 0.0)
    steps = np.full(n, horizon)
    terminated = np.zeros(n, dtype=bool)
    active = np.ones(n, dtype=bool)
    misses = 0
    stop = None

    # The controller first: what its reset costs is paid before a rig starts streaming states.
    controller.reset(n)
    try:
        states[:, 0] = target.reset(x0)
    except KeyboardInterrupt:
        target.stop()
        return [], 0, "interrupted"
    except TargetError as exc:  # e.g. a rig that would not come to rest: nothing ran
        target.stop()
        return [], 0, f"target stopped: {exc}"
    # What the encoders read, where the target says (sim with a sensor model): looked up once
    # here, so a target without it (hw) costs nothing per step.
    measure = getattr(target, "measured", None)
    measured = None
    if callable(measure) and isinstance(measure(), np.ndarray):
        measured = np.full((n, horizon, 2), np.nan)
    last_reward: np.ndarray | None = None
    clock = time.perf_counter_ns
    period_ns = round(dt * 1e9)
    pace = cfg.realtime and not target.paced
    next_tick = last_start = clock()
    x_true = states[:, 0]
    x_hat = None  # the estimate the next command acts on; None: the target makes it (read)
    t = 0
    try:
        for t in range(horizon):
            if pace:
                delay = next_tick - clock()
                sleep_until(next_tick, clock)
                if delay < -period_ns:
                    misses += 1  # started more than a period late
                next_tick += period_ns
            # On a paced target the step starts when the last step's sample arrived (the
            # target's step waited for it and returned then).
            t0 = clock()
            if x_hat is None:
                x_hat = target.read()
            if t:
                period[t] = (t0 - last_start) / 1e3
            last_start = t0
            u = np.asarray(controller(x_hat, last_reward), dtype=float).reshape(-1)
            t1 = clock()
            u = np.where(active, u, 0.0)
            latency[t] = (t1 - t0) / 1e3
            if t1 - t0 > period_ns:
                misses += 1
            estimates[:, t] = x_hat
            if measured is not None:  # the read's, out of the step's timed compute
                measured[:, t] = measure()
            u_applied, x_next, x_hat = target.step(u)
            # The task once a step: the reward of the state the command was computed for, then
            # the box on the state it led to.
            r = reward(x_true, u, dt)
            done = active & out_of_bounds(x_next)
            actions[:, t] = u
            applied[:, t] = u_applied
            rewards[:, t] = np.where(active, r, 0.0)
            mode = getattr(controller, "mode", None)
            if mode is not None:
                modes[:, t] = mode
            states[:, t + 1] = x_next
            x_true = x_next
            last_reward = r
            if done.any():
                terminated |= done
                steps[done] = t + 1
                active &= ~done
            if not active.any():
                break
        target.stop()  # the episode's end: zero volts now, not when the next one starts
    except KeyboardInterrupt:
        target.stop()
        stop = "interrupted"
        steps = np.minimum(steps, t)
    except TargetError as exc:  # a safety stop or a lost link: keep what ran, say why
        target.stop()
        stop = f"target stopped: {exc}"
        steps = np.minimum(steps, t)
        terminated[:] = True
    names = tuple(getattr(controller, "mode_names", (getattr(controller, "name", "controller"),)))
    switches = getattr(controller, "switches", None)
    episodes = []
    for i in range(n):
        T = int(steps[i])
        sw = [s for s in (switches[i] if switches else []) if s[0] < T]
        episodes.append(
            EpisodeResult(
                states=states[i, : T + 1].copy(),
                estimates=estimates[i, :T].copy(),
                actions=actions[i, :T].copy(),
                applied=applied[i, :T].copy(),
                rewards=rewards[i, :T].copy(),
                modes=modes[i, :T].copy(),
                mode_names=names,
                switches=sw,
                terminated=bool(terminated[i]),
                latency_us=latency[:T].copy(),
                period_us=period[:T].copy(),
                dt=dt,
                measured=measured[i, :T].copy() if measured is not None else np.zeros((0, 2)),
            )
        )
    return episodes, misses, stop
