"""Logs as identification data: encoder angles and the voltage that reached the motor.

A log holds one or more *segments*, each a run without a reset between its samples: the
episodes of a ``.rrd`` recording, the one device session of a ``.tlog``. Readers are found by
the file's suffix: ``.rrd`` (the project's recordings, here) and whatever the entry-point group
``ctrlbox.logs`` adds (``.tlog``: :func:`ctrlbox.hw.tlog.identification_segments`), so the core
reads a rig's log without importing ``ctrlbox.hw``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

LOG_GROUP = "ctrlbox.logs"
MIN_SECONDS = 1.0  # the shortest segment worth fitting (250 samples at 250 Hz)
MIN_MOTION_RAD = 0.02  # below this range on both angles a segment has not moved
MIN_VOLTS = 1e-3  # below this the motor was not driven


@dataclass(frozen=True)
class Segment:
    """One run of samples, ``N`` of them, ``dt`` apart.

    theta, alpha : (N,) encoder angles, rad (NaN where a sample was lost on the wire).
    voltage : (N,) the voltage on the motor from sample ``k`` to ``k + 1``, V (the last entry
        is not used).
    dt : sampling period, s.
    source : where it came from (``run.tlog``, ``run.rrd episode 2``).
    measured : the angles are what encoders read (True), or a simulation's exact state (False).
    """

    theta: np.ndarray
    alpha: np.ndarray
    voltage: np.ndarray
    dt: float
    source: str
    measured: bool = True

    @property
    def samples(self) -> int:
        return len(self.theta)

    def delayed_voltage(self, delay: int) -> np.ndarray:
        """(N,) the voltage as a motor ``delay`` samples late sees it (0 V before the first)."""
        return np.concatenate([np.zeros(delay), self.voltage])[: self.samples]

    @property
    def upright(self) -> bool:
        """Most samples within 90° of upright (closed-loop data about the inverted pendulum)."""
        alpha = self.alpha[np.isfinite(self.alpha)]
        return bool(np.mean(np.cos(alpha) < 0) > 0.5)


def read_rrd(path: Path) -> list[Segment]:
    """The episodes of a ``.rrd`` recording (``ctrlbox run|excite --record``) as segments.

    The angles are ``/measured/*`` (what a simulated sensor read, ``--sensor-model``) where the
    recording has them, else the recorded state ``/state/*``; the voltage is ``/input/voltage``
    (after the arm limit and the clamp).
    """
    from ctrlbox.recording.reader import read_chunks, read_scalar_rows

    read_chunks(path, content="/input/voltage")  # a clear error for a file that is no .rrd
    measured = True
    try:
        theta = read_scalar_rows(path, "/measured/theta")
        alpha = read_scalar_rows(path, "/measured/alpha")
    except ValueError:
        measured = False
        theta = read_scalar_rows(path, "/state/theta")
        alpha = read_scalar_rows(path, "/state/alpha")
    volts = read_scalar_rows(path, "/input/voltage")
    if not (len(theta["step"]) == len(alpha["step"]) == len(volts["step"])) or not np.array_equal(
        theta["step"], volts["step"]
    ):
        raise ValueError(f"{path}: the angles and the voltage are not logged at the same steps")
    segments = []
    for episode in np.unique(theta["episode"]):
        rows = theta["episode"] == episode
        times = theta["time"][rows]
        dt = float(np.median(np.diff(times))) if rows.sum() > 1 else 0.0
        segments.append(
            Segment(
                theta=theta["value"][rows],
                alpha=alpha["value"][rows],
                voltage=volts["value"][rows],
                dt=dt,
                source=f"{path.name} episode {int(episode)}",
                measured=measured,
            )
        )
    return segments


def readers() -> dict[str, Callable[[Path], list[Segment]]]:
    """Suffix → reader: ``.rrd`` and the ``ctrlbox.logs`` entry points (``.tlog``)."""
    from ctrlbox.registry import registered

    found: dict[str, Callable[[Path], list[Segment]]] = {".rrd": read_rrd}
    for name, ep in registered(LOG_GROUP).items():
        found.setdefault(name, lambda path, ep=ep: ep.load()(path))
    return found


def read_logs(paths: Sequence[str | Path]) -> list[Segment]:
    """Every segment of every log, checked: a known suffix, one sampling period, enough samples,
    motion and a driven motor. Raises ValueError with one line that says what to do."""
    known = readers()
    segments: list[Segment] = []
    for raw in paths:
        path = Path(raw)
        reader = known.get(path.suffix)
        if reader is None:
            raise ValueError(
                f"{path}: unknown log type {path.suffix or '(no suffix)'!r}; identify reads "
                f"{', '.join(sorted(known))} (ctrlbox excite --record X.rrd, or the .tlog "
                "of --target hw)"
            )
        if not path.is_file():
            raise ValueError(f"{path}: no such file")
        for segment in reader(path):
            check_segment(segment)
            segments.append(segment)
    if not segments:
        raise ValueError("no log given: ctrlbox identify LOG... (e.g. excite.rrd)")
    periods = {round(s.dt, 6) for s in segments}  # µs: a recording's times are ns
    if len(periods) > 1:
        raise ValueError(
            f"the logs have different sampling periods ({', '.join(f'{p:g}' for p in periods)} s): "
            "identify logs of one control rate together"
        )
    return segments


def check_segment(segment: Segment) -> None:
    """Refuse a segment that cannot identify anything, with what to do instead."""
    s = segment
    need = round(MIN_SECONDS / s.dt) if s.dt > 0 else 2
    if s.samples < need or not s.dt > 0:
        raise ValueError(
            f"{s.source}: {s.samples} samples, too short to identify (at least {need}, "
            f"{MIN_SECONDS:g} s): a truncated log? record a longer one "
            "(ctrlbox excite --duration 20)"
        )
    finite = np.isfinite(s.theta) & np.isfinite(s.alpha)
    if finite.sum() < need:
        raise ValueError(f"{s.source}: only {int(finite.sum())} samples arrived; need {need}")
    if not np.all(np.isfinite(s.voltage)):
        raise ValueError(f"{s.source}: the voltage is not finite everywhere")
    moved = max(np.ptp(s.theta[finite]), np.ptp(s.alpha[finite]))
    driven = float(np.max(np.abs(s.voltage[:-1])))
    if driven < MIN_VOLTS or moved < MIN_MOTION_RAD:
        what = "the motor was not driven" if driven < MIN_VOLTS else "the rig did not move"
        raise ValueError(
            f"{s.source}: no excitation ({what}: |V| ≤ {driven:.3g} V, angles within "
            f"{moved:.3g} rad): nothing to identify; record one with ctrlbox excite "
            "--signal prbs --amplitude 1 --duration 20 --record excite.rrd"
        )
