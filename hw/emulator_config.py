"""The emulated rig: settings (:class:`EmulatorConfig`) and counters (:class:`EmulatorStats`)."""

from __future__ import annotations

from collections import deque
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

import ctrlbox.values as values

INITIAL_STATES = ("hanging", "upright")
# The emulator runs beside the host on one machine: a loaded machine (trainings in the
# background) stalls the host for tens of ms, and 50 ms tripped a 60 s run. 250 ms (62 periods
# at 250 Hz) rides that out. A real rig should be stricter: see hw/PROTOCOL.md, "Safety".
DEFAULT_WATCHDOG_MS = 250


@dataclass
class EmulatorConfig(values.Checked):
    """What the emulated rig is and which faults it injects.

    Parameters
    ----------
    rate_hz : FURUTA_STATE rate, Hz; the plant steps ``1 / rate_hz`` per state.
    drop : probability that a state message is not sent (its ``seq`` is still used up).
    corrupt : probability that an outgoing frame (any message) has one random byte flipped.
    delay_ms : state messages leave this long after they were sampled, ms.
    disconnect_after : seconds after power-up to close the port and exit (a yanked cable).
    watchdog_ms : zero the motor when no command arrives for this long while enabled, ms.
    initial : ``"hanging"`` or ``"upright"`` (alpha = pi exactly), at rest, arm at 0. The
        encoders read 0 hanging, as if they had been zeroed there: upright is half a turn.
    alpha_offset : added to the initial pendulum angle, rad (breaks the upright's symmetry).
    voltage_limit : commands are clamped to +-voltage_limit, V.
    counts_per_rev : encoder resolution (both joints), counts per revolution.
    seed : seed of the fault injection (None: fresh entropy).
    params : plant parameter preset (``FurutaParams.preset``).
    backend : plant evaluation, ``"auto"`` (compiled C when a compiler is found) or ``"vm"``.
    backlog_s : unread output older than this is flushed, s (see the module docstring).
    """

    rate_hz: float = values.field(250.0, 0.0, 10_000.0, low_open=True, unit="Hz")
    drop: float = values.field(0.0, 0.0, 1.0)
    corrupt: float = values.field(0.0, 0.0, 1.0)
    delay_ms: float = values.field(0.0, 0.0, unit="ms")
    disconnect_after: float | None = values.field(None, 0.0, low_open=True, unit="s")
    watchdog_ms: int = values.field(DEFAULT_WATCHDOG_MS, 1, 65535, unit="ms")
    initial: str = values.field("hanging", choices=INITIAL_STATES)
    alpha_offset: float = 0.0
    voltage_limit: float = values.field(5.0, 0.0, low_open=True, unit="V")
    counts_per_rev: int = values.field(2048, 1, 65535)
    seed: int | None = None
    params: str = "paper"
    backend: str = "auto"
    backlog_s: float = values.field(0.25, 0.0, low_open=True, unit="s")


@dataclass
class EmulatorStats:
    """What happened since power-up."""

    ticks: int = 0
    states_sent: int = 0
    states_dropped: int = 0  # injected drops
    states_stale: int = 0  # not sent: sampled more than backlog_s before the emulator got to them
    frames_corrupted: int = 0
    frames_lost: int = 0  # the pty's buffer was full
    backlog_flushes: int = 0
    missed_ticks: int = 0  # ticks that started more than one period late
    commands: int = 0
    bad_commands: int = 0
    watchdog_trips: int = 0
    lateness_us: deque[float] = field(default_factory=lambda: deque(maxlen=1 << 16))

    def summary(self) -> dict[str, Any]:
        """The counters and tick lateness (wake-up after the grid) p50 / p99 / max in µs."""
        out = {k: v for k, v in asdict(self).items() if k != "lateness_us"}
        late = np.asarray(self.lateness_us) if self.lateness_us else np.zeros(1)
        p50, p99 = np.percentile(late, [50, 99])
        out["lateness_us"] = {"p50": float(p50), "p99": float(p99), "max": float(late.max())}
        return out
