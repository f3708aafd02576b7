"""Excitation for system identification: a known voltage signal, around hanging or added to a
stabilizer's command around upright (closed-loop identification).

Signals (one period, repeated for as long as the run lasts; every episode starts it at 0):

- ``chirp``: a logarithmic sweep from ``f_low`` to ``f_high`` Hz over ``period`` seconds
  (:func:`scipy.signal.chirp`), amplitude ``amplitude`` V.
- ``prbs``: a maximum-length binary sequence (:func:`scipy.signal.max_len_seq`, ``prbs_bits``
  bits, 2^bits − 1 long), ±``amplitude`` V, each bit held ``prbs_hold`` control steps: a flat
  spectrum up to about 0.44 / (hold · dt) Hz.
- ``multisine``: every harmonic of 1 / ``period`` Hz between ``f_low`` and ``f_high``, equal
  amplitudes, Schroeder's phases (a low crest factor), scaled to a peak of ``amplitude`` V.

``around = "upright"`` adds the signal to the command of ``stabilizer`` (default ``lqr``), which
holds the pendulum while the signal excites it; ``around = "hanging"`` (the default) sends the
signal alone. Either way the command goes through the target's soft arm limit and clamp, as every
command does. ``ctrlbox excite`` runs it (``ctrlbox excite --help``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

import ctrlbox.values as values
from ctrlbox.controllers.base import ControlContext, ControllerBase, ControllerError, as_batch

SIGNALS = ("chirp", "prbs", "multisine")


@dataclass(frozen=True)
class ExciteOptions(values.Checked):
    """Options of :class:`ExcitationController`.

    signal : chirp, prbs or multisine (module docstring).
    amplitude : peak voltage of the signal, V.
    f_low, f_high : the band of chirp and multisine, Hz (f_high below the control rate's Nyquist).
    period : the chirp's sweep and the multisine's period, s (its lowest harmonic is 1 / period).
    prbs_bits : length of the PRBS, 2^bits − 1 bits.
    prbs_hold : control steps each PRBS bit is held.
    around : hanging (the signal alone) or upright (added to the stabilizer's command).
    stabilizer : the registered controller that holds upright with around = upright.
    """

    signal: str = values.field("chirp", choices=SIGNALS)
    amplitude: float = values.field(1.0, 0.0, 24.0, low_open=True)
    f_low: float = values.field(0.2, 0.0, 1000.0, low_open=True)
    f_high: float = values.field(10.0, 0.0, 1000.0, low_open=True)
    period: float = values.field(10.0, 0.01, 3600.0)
    prbs_bits: int = values.field(9, 2, 20)
    prbs_hold: int = values.field(4, 1, 10_000)
    around: str = values.field("hanging", choices=("hanging", "upright"))
    stabilizer: str = "lqr"


def excitation(opts: ExciteOptions, dt: float) -> np.ndarray:
    """One period of the signal, sampled at the control period ``dt`` (V, one value a step)."""
    from scipy import signal as sig

    nyquist = 0.5 / dt
    if opts.signal != "prbs":
        if not opts.f_low < opts.f_high:
            raise ControllerError(
                f"excite: f_low ({opts.f_low:g} Hz) must be below f_high ({opts.f_high:g} Hz)"
            )
        if opts.f_high >= nyquist:
            raise ControllerError(
                f"excite: f_high ({opts.f_high:g} Hz) must be below the control rate's Nyquist "
                f"frequency, {nyquist:g} Hz"
            )
    if opts.signal == "chirp":
        t = np.arange(max(1, round(opts.period / dt))) * dt
        return opts.amplitude * sig.chirp(
            t, f0=opts.f_low, t1=opts.period, f1=opts.f_high, method="logarithmic", phi=-90
        )
    if opts.signal == "prbs":
        bits = sig.max_len_seq(opts.prbs_bits)[0]
        return np.repeat(opts.amplitude * (2.0 * bits - 1.0), opts.prbs_hold)
    n = max(2, round(opts.period / dt))
    period = n * dt  # whole steps: the harmonics of the sampled period
    k = np.arange(math.ceil(opts.f_low * period), math.floor(opts.f_high * period) + 1)
    if len(k) == 0:
        raise ControllerError(
            f"excite: no harmonic of 1/{period:g} s lies in [{opts.f_low:g}, {opts.f_high:g}] Hz: "
            "widen the band or lengthen the period"
        )
    phases = -math.pi * np.arange(len(k)) * (np.arange(len(k)) + 1) / len(k)  # Schroeder
    t = np.arange(n) * dt
    u = np.cos(2 * math.pi * np.outer(t, k / period) + phases).sum(axis=1)
    return opts.amplitude * u / np.abs(u).max()


class ExcitationController(ControllerBase):
    """A known excitation signal, alone around hanging or added to a stabilizer around upright.

    Law
    ---
    ``u_t = s(t mod N)`` (``around = hanging``) or ``u_t = stabilizer(x_t) + s(t mod N)``
    (``around = upright``), ``s`` one period of N steps of the chosen signal (module docstring).

    Options
    -------
    See :class:`ExciteOptions`. Valid anywhere the target's arm limit keeps the arm; the
    stabilizer's own validity (near upright) applies with ``around = upright``.
    """

    name: ClassVar[str] = "excite"
    Options: ClassVar[type] = ExciteOptions

    def __init__(self, ctx: ControlContext, **options: object) -> None:
        super().__init__(ctx, **options)
        opts: ExciteOptions = self.options
        self.signal = excitation(opts, ctx.dt)
        self.stabilizer = None
        if opts.around == "upright":
            from ctrlbox.registry import make_controller

            try:
                self.stabilizer = make_controller(opts.stabilizer, ctx)
            except ValueError as exc:  # ControllerError: an unknown name lists the valid ones
                raise ControllerError(f"excite: stabilizer {opts.stabilizer!r}: {exc}") from exc
        self._t = 0

    def reset(self, batch_size: int = 1) -> None:
        self._t = 0
        if self.stabilizer is not None:
            self.stabilizer.reset(batch_size)

    def __call__(self, x: np.ndarray, reward: np.ndarray | None = None) -> np.ndarray:
        x = as_batch(x)
        s = self.signal[self._t % len(self.signal)]
        self._t += 1
        if self.stabilizer is None:
            return np.full(x.shape[0], s)
        return np.asarray(self.stabilizer(x, reward), dtype=float).reshape(-1) + s
