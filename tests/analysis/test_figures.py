"""The report's figures draw what the data say: a wrapped angle breaks its line instead of
drawing a bar across the panel, and a contrast's figure has a dot for every seed."""

from __future__ import annotations

import numpy as np
import pytest

from ctrlbox.analysis.report import figures


def test_a_spinning_pendulum_breaks_its_line_at_every_wrap():
    # Three and a half turns at constant speed: the wrapped angle jumps 2π three times.
    t = np.linspace(0.0, 1.0, 700)
    unwrapped = 7 * np.pi * t - 0.3
    wrapped = np.angle(np.exp(1j * unwrapped))
    rate = np.full_like(t, 7 * np.pi)
    alpha, alpha_dot = figures.break_at_wraps(wrapped, rate)
    turns = int(np.sum(np.abs(np.diff(wrapped)) > np.pi))
    assert turns == 3  # the reference: how many times the unwrapped angle passes ±π
    assert np.isnan(alpha).sum() == turns and np.isnan(alpha_dot).sum() == turns
    # between the breaks every drawn segment is a small step, no bar from +π to −π
    for piece in np.split(alpha, np.flatnonzero(np.isnan(alpha))):
        piece = piece[~np.isnan(piece)]
        assert np.all(np.abs(np.diff(piece)) < 0.1)
    assert np.array_equal(alpha[~np.isnan(alpha)], wrapped)  # nothing else changed


def test_a_swing_that_never_wraps_is_drawn_whole():
    alpha = 0.5 * np.sin(np.linspace(0, 6, 200))
    out, _ = figures.break_at_wraps(alpha, np.cos(alpha))
    assert not np.isnan(out).any() and len(out) == 200


def test_the_seed_figure_draws_a_dot_for_every_seed(tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    drawn: list[np.ndarray] = []
    import matplotlib.axes

    original = matplotlib.axes.Axes.plot

    def spy(self, x, y, *args, **kwargs):
        if args and args[0] == "o":
            drawn.append(np.asarray(y))
        return original(self, x, y, *args, **kwargs)

    monkeypatch.setattr(matplotlib.axes.Axes, "plot", spy)
    panels = {"σ = 0": {"DT, timestep none": [0.7, 5.9, 0.8], "DLSTM": [5.98]}, "empty": {}}
    path = figures.seed_dots(panels, 6.0, "t", tmp_path / "f.png")
    assert path is not None and path.stat().st_size > 0
    assert [list(v) for v in drawn] == [[0.7, 5.9, 0.8], [5.98]]
    assert figures.seed_dots({"a": {"DT": []}}, 6.0, "t", tmp_path / "g.png") is None
