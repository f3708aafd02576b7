"""Timing helpers of the benchmarks: interleaved repeats, paired ratios, one result table.

The machine is noisy, so two things being compared are timed in alternating order within every
repeat, and their ratio is taken per repeat (paired) before the median: a slow phase of the machine
then slows both sides of a pair instead of one side of the comparison.
"""

from __future__ import annotations

import gc
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# The benchmarks run as scripts from a checkout: make ``ctrlbox`` importable without an install.
ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

# A timed body: runs its workload once and returns (elapsed ns, number of units done).
Body = Callable[[], tuple[int, int]]


def timed_loop(fn: Callable[[], object], number: int) -> Body:
    """A body that calls ``fn`` ``number`` times; its unit is one call."""

    def body() -> tuple[int, int]:
        t0 = time.perf_counter_ns()
        for _ in range(number):
            fn()
        return time.perf_counter_ns() - t0, number

    return body


def calibrate(fn: Callable[[], object], target_s: float = 0.02, max_number: int = 100_000) -> int:
    """How many calls of ``fn`` take about ``target_s`` seconds (at least 1)."""
    fn()  # warm-up: first-call allocations, caches
    number = 1
    while True:
        t0 = time.perf_counter_ns()
        for _ in range(number):
            fn()
        elapsed = (time.perf_counter_ns() - t0) * 1e-9
        if elapsed > target_s / 4 or number >= max_number:
            return max(1, min(max_number, int(number * target_s / max(elapsed, 1e-9))))
        number *= 4


def interleave(bodies: dict[str, Body], repeats: int) -> dict[str, np.ndarray]:
    """Time every body ``repeats`` times, rotating their order; ns per unit, shape (repeats,)."""
    names = list(bodies)
    out = {name: np.empty(repeats) for name in names}
    for body in bodies.values():  # warm-up
        body()
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        for r in range(repeats):
            order = names[r % len(names) :] + names[: r % len(names)]
            for name in order:
                elapsed, units = bodies[name]()
                out[name][r] = elapsed / units
    finally:
        if gc_was_enabled:
            gc.enable()
    return out


@dataclass(frozen=True)
class Stat:
    median: float
    p10: float
    p90: float

    @classmethod
    def of(cls, values: np.ndarray) -> Stat:
        p10, median, p90 = np.percentile(values, [10, 50, 90])
        return cls(float(median), float(p10), float(p90))


@dataclass(frozen=True)
class Row:
    """One measurement: its value over repeats and, optionally, its speedup over a reference.

    ``speedup`` is the reference's time divided by this one's, per repeat (> 1: this is faster).
    """

    group: str
    name: str
    unit: str
    value: Stat
    reference: str = ""
    speedup: Stat | None = None
    note: str = ""


def time_rows(
    group: str,
    ns_per_unit: dict[str, np.ndarray],
    unit: str = "µs",
    reference: str | None = None,
    throughput: float | None = None,
    notes: dict[str, str] | None = None,
    no_ratio: tuple[str, ...] = (),
) -> list[Row]:
    """Rows from :func:`interleave` output.

    ``unit="µs"`` reports time per unit; with ``throughput=k`` the value is ``k`` units per second
    divided by 1e6 (e.g. million states per second for ``k`` states per timed unit). Names in
    ``no_ratio`` (parts of another measurement, say) get no speedup.
    """
    rows = []
    notes = notes or {}
    for name, ns in ns_per_unit.items():
        value = Stat.of(ns * 1e-3) if throughput is None else Stat.of(throughput * 1e3 / ns)
        speedup = None
        if reference is not None and name != reference and name not in no_ratio:
            speedup = Stat.of(ns_per_unit[reference] / ns)
        rows.append(Row(group, name, unit, value, reference or "", speedup, notes.get(name, "")))
    return rows


def format_table(rows: list[Row]) -> str:
    """A plain-text table of rows, grouped as given."""
    header = ("group", "measurement", "median", "p10", "p90", "unit", "speedup vs ref [p10, p90]")
    lines = []
    for row in rows:
        v = row.value
        if row.speedup is not None:
            s = row.speedup
            ratio = f"{s.median:6.2f}x [{s.p10:.2f}, {s.p90:.2f}] vs {row.reference}"
        elif row.reference == row.name:
            ratio = "(reference)"
        else:
            ratio = ""
        if row.note:
            ratio = f"{ratio}  {row.note}".strip()
        lines.append(
            (row.group, row.name, _num(v.median), _num(v.p10), _num(v.p90), row.unit, ratio)
        )
    widths = [max(len(r[i]) for r in [header, *lines]) for i in range(len(header))]
    out = []
    for i, line in enumerate([header, *lines]):
        cells = [
            c.ljust(w) if j in (0, 1, 5, 6) else c.rjust(w)
            for j, (c, w) in enumerate(zip(line, widths, strict=True))
        ]
        out.append("  ".join(cells).rstrip())
        if i == 0:
            out.append("  ".join("-" * w for w in widths))
    return "\n".join(out)


def _num(x: float) -> str:
    return f"{x:.0f}" if abs(x) >= 1000 else f"{x:.3g}"


# --------------------------------------------------------------------------- latency tails
_GC = {"collections": 0, "ns": 0, "start": 0}


def _gc_callback(phase: str, info: dict) -> None:
    if phase == "start":
        _GC["start"] = time.perf_counter_ns()
    else:
        _GC["collections"] += 1
        _GC["ns"] += time.perf_counter_ns() - _GC["start"]


class TailProbe:
    """Per-call wall time of a step, and what happened during each call, to say what a latency
    tail is made of: this thread's CPU time (``time.thread_time_ns``: the rest of the wall time
    the thread was not running), involuntary context switches and minor page faults
    (``getrusage(RUSAGE_THREAD)``), garbage collections (``gc.callbacks``) and the net Python
    blocks allocated (``sys.getallocatedblocks``). The probes are read outside the timed window,
    which holds the call alone."""

    def __init__(self, n: int) -> None:
        import resource

        self._rusage = lambda: resource.getrusage(resource.RUSAGE_THREAD)
        self.wall = np.zeros(n)
        self.cpu = np.zeros(n)
        self.switches = np.zeros(n)
        self.faults = np.zeros(n)
        self.gc = np.zeros(n)
        self.gc_ns = np.zeros(n)
        self.blocks = np.zeros(n)
        if _gc_callback not in gc.callbacks:
            gc.callbacks.append(_gc_callback)
        for i in range(min(n, 50)):  # the probe's own blocks (its rusage records, its ints)
            self.call(i, lambda: None)
        self._own_blocks = float(np.median(self.blocks[: min(n, 50)]))

    def call(self, i: int, fn: Callable[[], object]) -> None:
        """Call ``fn`` once as call ``i``."""
        clock, cpu = time.perf_counter_ns, time.thread_time_ns
        r0, b0, g0, gns0 = self._rusage(), sys.getallocatedblocks(), _GC["collections"], _GC["ns"]
        c0 = cpu()
        t0 = clock()
        fn()
        t1 = clock()
        c1 = cpu()
        r1, b1 = self._rusage(), sys.getallocatedblocks()
        self.wall[i], self.cpu[i] = t1 - t0, c1 - c0
        self.switches[i] = r1.ru_nivcsw - r0.ru_nivcsw
        self.faults[i] = r1.ru_minflt - r0.ru_minflt + r1.ru_majflt - r0.ru_majflt
        self.gc[i], self.gc_ns[i] = _GC["collections"] - g0, _GC["ns"] - gns0
        self.blocks[i] = b1 - b0

    def summary(self) -> dict[str, float]:
        """Wall p50 / p99 / max and CPU p50 / p99 (µs); of the calls above the wall p99 (the
        tail): the share with an involuntary context switch, with a collection, with a page
        fault, and their median time off the CPU (wall - CPU, µs); over all calls: collections,
        page faults and net blocks allocated a call."""
        wall, cpu = self.wall / 1e3, self.cpu / 1e3
        p99 = np.percentile(wall, 99)
        tail = wall > p99
        n = max(int(tail.sum()), 1)
        return {
            "p50": float(np.median(wall)),
            "p99": float(p99),
            "max": float(wall.max()),
            "cpu_p50": float(np.median(cpu)),
            "cpu_p99": float(np.percentile(cpu, 99)),
            "tail_switched": float((self.switches[tail] > 0).sum() / n),
            "tail_gc": float((self.gc[tail] > 0).sum() / n),
            "tail_faults": float((self.faults[tail] > 0).sum() / n),
            "tail_off_cpu": float(np.median(np.maximum(wall[tail] - cpu[tail], 0.0))),
            "collections": float(self.gc.sum()),
            "gc_ms": float(self.gc_ns.sum() / 1e6),
            "faults_per_call": float(self.faults.mean()),
            "blocks_per_call": float(np.median(self.blocks)) - self._own_blocks,
        }
