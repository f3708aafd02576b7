"""A controller made slow on purpose, for the tests of keeping up with the period (the loop on the
real-time sim target, tests/core/test_loop.py, and the hardware path, tests/hw/test_load.py)."""

from __future__ import annotations

import time

import numpy as np


class Sleepy:
    """Each step sleeps ``seconds`` (longer than the period, where a test wants overruns)."""

    name = "sleepy"

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds

    def reset(self, batch_size: int = 1) -> None:
        pass

    def __call__(self, x: np.ndarray, reward: np.ndarray | None = None) -> np.ndarray:
        time.sleep(self.seconds)
        return np.zeros(x.shape[0])
