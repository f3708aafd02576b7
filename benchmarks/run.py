"""Run every benchmark and print one table (``make bench``).

Each measurement is the median, 10th and 90th percentile over repeats; where two things are
compared, their repeats are interleaved and the speedup (reference time / this time, > 1 is
faster) is computed per repeat. Only stdlib timing (``time.perf_counter_ns``) and numpy. The whole
run stays under two minutes; ``--quick`` cuts the repeats for a smoke test.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np
from bench_controllers import bench_controllers
from bench_env import bench_env
from bench_learned import bench_learned
from bench_mpc import bench_mpc
from bench_rollout import bench_rollout
from bench_training import bench_training
from timing import Row, format_table


def learned(calls: int | None = None, train_steps: int = 0, quick: bool = False) -> list[Row]:
    """The learned part: per-step latency (bench_learned.py), then training throughput, lone
    cells against packs (bench_training.py, which times the lone training steps and the
    references itself; ``train_steps`` > 0 adds bench_learned's own training rows)."""
    rows = bench_learned(**({} if calls is None else {"calls": calls}), train_steps=train_steps)
    return rows + bench_training(**({"repeats": 1, "sizes": (3,)} if quick else {}))


PARTS = {
    "env": bench_env,
    "rollout": bench_rollout,
    "controllers": bench_controllers,
    "learned": learned,
    "mpc": bench_mpc,
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="few repeats, small batches")
    parser.add_argument(
        "--only",
        default=",".join(PARTS),
        help=f"comma-separated parts to run, of {', '.join(PARTS)} (default: all)",
    )
    parser.add_argument(
        "--save",
        metavar="PATH",
        help="also write the learned policies' per-step latency (p50, p99) as JSON, for the "
        "report (e.g. analysis/results/latency.json)",
    )
    args = parser.parse_args(argv)
    only = [p.strip() for p in args.only.split(",") if p.strip()]
    unknown = sorted(set(only) - set(PARTS))
    if unknown:
        parser.error(f"unknown part(s) {', '.join(unknown)}; valid: {', '.join(PARTS)}")

    import casadi
    import gymnasium

    print(
        f"python {platform.python_version()}, numpy {np.__version__}, casadi {casadi.__version__}, "
        f"gymnasium {gymnasium.__version__}; {platform.machine()}, {os.cpu_count()} CPUs"
    )
    t0 = time.perf_counter()
    rows: list[Row] = []
    quick = {
        "env": dict(repeats=3),
        "rollout": dict(batch_sizes=(1, 100), repeats=3),
        "controllers": dict(calls=1000),
        "learned": dict(calls=100, quick=True),
        "mpc": dict(horizons=(25,), rti_steps=100, ipopt_steps=10, codegen_horizons=()),
    }
    for part in PARTS:
        if part in only:
            rows += PARTS[part](**(quick[part] if args.quick else {}))
    print(format_table(rows))
    if args.save:
        from bench_learned import LATENCY

        from ctrlbox.atomic import write_json

        write_json(
            args.save,
            {
                "rows": LATENCY,
                "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
                "date": time.strftime("%Y-%m-%d"),
                "command": "python benchmarks/run.py --only learned --save PATH",
            },
            indent=1,
        )
        print(f"latency rows written to {args.save}")
    print(f"total {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
