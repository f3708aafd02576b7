"""``ctrlbox grid verify``: retrain one cell from what its result file records, and say whether
the retrained cell reproduces it.

What must be bit-identical is compared as such and named (the dataset's SHA-256 is checked
before anything trains; the budget and the cell against the experiment file; the loss trace of
the first epoch against the recorded one). The returns are judged by a stated rule, on the
evaluation episodes paired by their start states (the evaluation after epoch E is seeded
``10000 + E - 1`` whatever trained the policy, so episode i of the recorded and of the retrained
cell start from the same state):

    the cells disagree when the mean paired difference is larger than ATOL (in return units)
    and a two-sided paired t-test rejects a zero mean difference at alpha = 0.01.

The tolerance lets a difference too small to matter pass however consistent it is (another CPU
rounds differently); the test lets a larger difference pass that the episodes' spread cannot
tell from noise. With few episodes only a very consistent difference is significant: the
verdict says so.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

ALPHA = 0.01
ATOL = 0.01
# The first logged loss values compared bit for bit: the first epoch's loss blocks.
FIRST_LOSSES = 10


@dataclass(frozen=True)
class PairedVerdict:
    n: int
    recorded_mean: float
    recorded_std: float
    retrained_mean: float
    retrained_std: float
    mean_difference: float  # retrained - recorded, episode by episode
    p_value: float
    agrees: bool
    identical: bool  # every episode's return the same to the last bit
    low_power: bool  # too few episodes for the test to reject anything but a constant shift


def paired_t_p_value(differences: Sequence[float]) -> float:
    """Two-sided p-value of the paired t-test of ``differences`` against a zero mean: 1 when all
    are 0 (to rounding), 0 when all are the same nonzero value (no spread: the shift is
    certain)."""
    from scipy import stats

    n = len(differences)
    mean = math.fsum(differences) / n
    if n < 2:
        return 1.0 if mean == 0 else 0.0
    scale = max(1.0, max(abs(d) for d in differences))
    if abs(mean) <= 1e-12 * scale:  # rounding of equal returns (x + c - c): no difference
        mean = 0.0
    sd = math.sqrt(math.fsum((d - mean) ** 2 for d in differences) / (n - 1))
    if sd <= 1e-12 * scale:
        return 1.0 if mean == 0 else 0.0
    t = mean / (sd / math.sqrt(n))
    return float(2 * stats.t.sf(abs(t), n - 1))


def judge_returns(
    recorded: Sequence[float], retrained: Sequence[float], alpha: float = ALPHA, atol: float = ATOL
) -> PairedVerdict:
    """The rule of this module's docstring on two lists of returns paired episode by episode."""
    import numpy as np

    if len(recorded) != len(retrained) or len(recorded) == 0:
        raise ValueError(
            f"the returns cannot be paired: {len(recorded)} recorded, {len(retrained)} retrained"
        )
    a = np.asarray(recorded, dtype=float)
    b = np.asarray(retrained, dtype=float)
    diff = (b - a).tolist()
    mean_diff = math.fsum(diff) / len(diff)
    p = paired_t_p_value(diff)
    agrees = not (abs(mean_diff) > atol and p < alpha)
    # A paired t-test at 0.01 rejects only where the differences' spread is below the shift
    # times sqrt(n) / t(0.995, n - 1): 2 % of it for 2 episodes, 17 % for 3, 34 % for 4. On so
    # few episodes the rule catches shifts, not noisy differences; the verdict says so.
    return PairedVerdict(
        n=len(diff),
        recorded_mean=float(a.mean()),
        recorded_std=float(a.std()),
        retrained_mean=float(b.mean()),
        retrained_std=float(b.std()),
        mean_difference=mean_diff,
        p_value=p,
        agrees=agrees,
        identical=bool(np.array_equal(a, b)),
        low_power=len(diff) < 5,
    )


def first_difference(recorded: Sequence[float], retrained: Sequence[float]) -> str | None:
    """None where the two lists are the same to the last bit; else where they first differ."""
    if list(recorded) == list(retrained):
        return None
    for i, (x, y) in enumerate(zip(recorded, retrained, strict=False)):
        if x != y:
            return f"at value {i + 1}: {x!r} recorded, {y!r} retrained"
    return f"{len(recorded)} values recorded, {len(retrained)} retrained"


def first_losses(result: dict) -> list[float]:
    """The first logged loss values of a result: its first epoch's loss blocks (means over
    blocks of steps), or the first epoch's mean loss where the result has no blocks."""
    first = result["learning_curve"][0]
    blocks = first.get("loss_blocks") or [first["loss"]]
    return [float(x) for x in blocks[:FIRST_LOSSES]]


def base_commit(commit: str) -> str:
    """``abc123`` of ``abc123+dirty``."""
    return commit.removesuffix("+dirty")


def describe_rule(alpha: float, atol: float) -> str:
    return (
        f"rule: returns paired episode by episode (same start states); the cells disagree when "
        f"|mean paired difference| > {atol:g} and a two-sided paired t-test rejects a zero mean "
        f"difference at alpha = {alpha:g}"
    )
