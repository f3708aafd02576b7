"""Solve time of the nonlinear MPC (`mpc`) per tick, and its closed-loop return, against the
horizon (``make bench BENCH="--only mpc"``).

A swing-up from hanging (the swing-up task's first start, seed 0) is simulated through the
model with the task's soft arm limit, one episode at a time, pinned to one CPU where the OS
allows it. Each tick is one solve: the real-time iteration (``solver=rti``: one Gauss-Newton SQP
step, HPIPM; with the QP's preparation compiled to C, ``codegen=true``, at the default horizon)
and a full ipopt solve (``solver=ipopt``, the exact reference, on a shorter stretch: it is
slow). The first tick (a cold start) is left out of the percentiles. The return is the task's
over the simulated steps (a full episode, 1500 steps, reaches at most 6.0).
"""

from __future__ import annotations

import os
import time

import numpy as np
from timing import Row, Stat

HORIZONS = (25, 50, 100)
RTI_STEPS = 1500  # a full episode
IPOPT_STEPS = 150  # 0.6 s: the swing-up's first half
CODEGEN_HORIZONS = (50,)  # compiling the preparation takes minutes per horizon the first time
P99_GOAL_US = 2000.0  # at the default horizon (50)


def _episode(controller, steps: int) -> tuple[float, np.ndarray, float]:
    from ctrlbox.targets.safety import soft_arm_limit
    from ctrlbox.tasks.furuta import reward

    model, dt = controller.ctx.model, controller.ctx.dt
    x = np.random.default_rng(0).normal(0.0, 0.01, 4)  # the swing-up task's start
    controller.reset(1)
    total, t0 = 0.0, time.perf_counter()
    for _ in range(steps):
        u = controller(x)
        total += float(reward(x[None], u, dt)[0])
        x = model.step(x, float(soft_arm_limit(x[None], u)[0]), dt)
    wall = time.perf_counter() - t0
    return total, np.asarray(controller.solve_us[1:]), wall


def bench_mpc(
    horizons: tuple[int, ...] = HORIZONS,
    rti_steps: int = RTI_STEPS,
    ipopt_steps: int = IPOPT_STEPS,
    codegen_horizons: tuple[int, ...] = CODEGEN_HORIZONS,
) -> list[Row]:
    from ctrlbox import FurutaModel
    from ctrlbox.controllers.base import ControlContext
    from ctrlbox.controllers.mpc import MPCController

    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core
    ctx = ControlContext(model=FurutaModel(), dt=0.004, task="swingup")
    rows: list[Row] = []
    cases = [(h, "rti", False, rti_steps) for h in horizons]
    cases += [(h, "rti", True, rti_steps) for h in horizons if h in codegen_horizons]
    cases += [(h, "ipopt", False, ipopt_steps) for h in horizons]
    for horizon, solver, codegen, steps in cases:
        mpc = MPCController(ctx, horizon=horizon, solver=solver, codegen=codegen)
        ret, us, wall = _episode(mpc, steps)
        p50, p99, top = np.percentile(us, [50, 99, 100])
        label = f"{solver}{' codegen' if codegen else ''} N={horizon} ({horizon * 0.02:g} s)"
        goal = ""
        if solver == "rti" and horizon == 50:
            verdict = "ok" if p99 <= P99_GOAL_US else "OVER"
            goal = f"; goal p99 ≤ {P99_GOAL_US / 1e3:g} ms: {verdict}"
        s = mpc.stats()
        rows.append(
            Row(
                "mpc solve",
                label,
                "µs/tick",
                Stat.of(us),
                note=(
                    f"p50 {p50:.0f} p99 {p99:.0f} max {top:.0f} µs; return {ret:.3f} over "
                    f"{steps} steps; fallbacks {s['mpc_fallbacks']}, unconverged "
                    f"{s['mpc_unconverged']}{goal}"
                ),
            )
        )
        print(f"{label}: {rows[-1].note} ({wall:.0f} s)", flush=True)
    return rows


if __name__ == "__main__":
    from timing import format_table

    print(format_table(bench_mpc()))
