"""The report's statistics over seeds: per-seed counts against the hold/fall thresholds, effects
paired seed against seed, and Welch's t-test between two models' seeds.

Every test here is over training seeds (one number a seed: its mean over the evaluation
episodes), never over episodes. Welch's test is :func:`scipy.stats.ttest_ind` with
``equal_var=False`` (scipy is a dependency of the analysis: :func:`results_table.mean_ci` uses its
Student t already). With two seeds or fewer on a side, or no spread on either side, the test is
undefined and says so instead of a p-value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

ALPHA = 0.05  # p below this: the difference is significant


@dataclass(frozen=True)
class Welch:
    """Welch's t-test of ``a`` against ``b`` (two-sided)."""

    mean_a: float
    mean_b: float
    n_a: int
    n_b: int
    t: float | None
    p: float | None  # None where the test is undefined (fewer than 2 seeds a side, no spread)

    @property
    def significant(self) -> bool:
        return self.p is not None and self.p < ALPHA

    def text(self) -> str:
        """``Welch p = 0.012`` / ``Welch p = 0.061, not significant`` / why there is no p."""
        if self.p is None:
            if min(self.n_a, self.n_b) < 2:
                return "no Welch test: fewer than 2 seeds on a side"
            return "no Welch test: no spread over the seeds on either side"
        shown = f"{self.p:.3f}" if self.p >= 0.001 else f"{self.p:.1e}"
        return f"Welch p = {shown}" + ("" if self.significant else ", not significant")


def welch(a: list[float], b: list[float]) -> Welch:
    """Welch's unequal-variance t-test of the seeds ``a`` against ``b``."""
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    mean_a = float(x.mean()) if len(x) else math.nan
    mean_b = float(y.mean()) if len(y) else math.nan
    if len(x) < 2 or len(y) < 2:
        return Welch(mean_a, mean_b, len(x), len(y), None, None)
    if x.std(ddof=1) == 0 and y.std(ddof=1) == 0:
        return Welch(mean_a, mean_b, len(x), len(y), None, None)
    from scipy import stats

    res = stats.ttest_ind(x, y, equal_var=False)
    return Welch(mean_a, mean_b, len(x), len(y), float(res.statistic), float(res.pvalue))


@dataclass(frozen=True)
class Paired:
    """``a`` minus ``b``, seed against seed, over the seeds both have."""

    seeds: tuple[int, ...]
    differences: tuple[float, ...]

    @property
    def n(self) -> int:
        return len(self.seeds)

    @property
    def mean(self) -> float:
        return float(np.mean(self.differences))

    def text(self) -> str:
        """``+0.018 (seed 0)`` or ``-0.157 over seeds 0, 1, 2 (from -0.278 to +0.018)``."""
        if self.n == 1:
            return f"{self.differences[0]:+.3f} (seed {self.seeds[0]} against seed {self.seeds[0]})"
        return (
            f"{self.mean:+.3f}, mean over seeds {', '.join(map(str, self.seeds))} paired seed "
            f"against seed (from {min(self.differences):+.3f} to {max(self.differences):+.3f})"
        )


def paired(a: dict[int, float], b: dict[int, float]) -> Paired | None:
    """The effect of ``a`` over ``b`` (seed -> value each), seed against seed; None where no seed is
    in both."""
    seeds = tuple(sorted(set(a) & set(b)))
    if not seeds:
        return None
    return Paired(seeds, tuple(a[s] - b[s] for s in seeds))


def count_at_least(values: list[float], threshold: float) -> int:
    return sum(v >= threshold for v in values)


def count_below(values: list[float], threshold: float) -> int:
    return sum(v < threshold for v in values)


# ---------------------------------------------------------------------- stabilization, per seed

HOLDS = 5.5  # a stabilization return that holds the pendulum upright (of 6.0)
FAILS = 3.0  # below this a stabilization run has fallen in most episodes


def _values(seeds: dict[int, float]) -> str:
    return ", ".join(f"{v:.3f}" for v in seeds.values())


def seed_state(seeds: dict[int, float]) -> str:
    """holds (every seed ≥ HOLDS), falls (every seed < FAILS), mixed, or none (no seed)."""
    v = list(seeds.values())
    if not v:
        return "none"
    if count_at_least(v, HOLDS) == len(v):
        return "holds"
    if count_below(v, FAILS) == len(v):
        return "falls"
    return "mixed"


def seed_text(seeds: dict[int, float]) -> str:
    """``holds on 3 of 3 seeds (5.987, 5.986, 5.987)``; ``holds on 1, falls on 1, neither on 1 of
    3 seeds (...)``."""
    v = list(seeds.values())
    n, k, j = len(v), count_at_least(v, HOLDS), count_below(v, FAILS)
    if k == n:
        head = f"holds on {k} of {n} seeds"
    elif j == n:
        head = f"falls on {j} of {n} seeds"
    elif k == 0 and j == 0:
        head = f"neither holds nor falls on {n} of {n} seeds"
    else:
        parts = [f"holds on {k}", f"falls on {j}", f"neither on {n - k - j}"]
        head = ", ".join(p for p in parts if not p.endswith(" 0")) + f" of {n} seeds"
    return f"{head} ({_values(seeds)})"


def ahead(a: dict[int, float], b: dict[int, float], thresholds: bool) -> tuple[int, str]:
    """+1 where ``a`` is ahead of ``b``, -1 where ``b`` of ``a``, 0 where not separated; and the
    test's text. Ahead: Welch significant, the higher mean, and (``thresholds``: a stabilization)
    more seeds holding."""
    w = welch(list(a.values()), list(b.values()))
    if not w.significant:
        return 0, w.text()
    sign = 1 if w.mean_a > w.mean_b else -1
    if thresholds:
        ka = count_at_least(list(a.values()), HOLDS)
        kb = count_at_least(list(b.values()), HOLDS)
        if (ka - kb) * sign <= 0:
            return 0, w.text() + ", but no more seeds hold: not counted"
    return sign, w.text()
