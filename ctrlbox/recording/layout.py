"""The viewer layout of a recording: the blueprint that ships in every .rrd, the y ranges of its
input and reward plots, and the rate scale of its phase portraits."""

from __future__ import annotations

from typing import Any

import numpy as np

from ctrlbox.model.params import FurutaParams
from ctrlbox.tasks.furuta import CONTROL_RATE_HZ

# The input plot spans the amplifier's range and a fifth more: the voltage that reached the motor
# always fits, and so does a command the clamp cut by up to a fifth (a swing-up's -5.4 V).
INPUT_MARGIN = 1.2


def input_axis_range(params: FurutaParams) -> tuple[float, float]:
    """The input plot's y range, V: ±1.2 × the voltage limit (±6 V for the default 5 V)."""
    v = INPUT_MARGIN * float(params.voltage_limit)
    return -v, v


def reward_axis_range(dt: float) -> tuple[float, float]:
    """The reward plot's y range: a step's reward is ``exp(−cost)·dt`` in (0, dt], with 5 %
    around it, so 0 and the ceiling both show (0.004 at 250 Hz)."""
    return -0.05 * dt, 1.05 * dt


def phase_rate_scale(params: FurutaParams) -> float:
    """ω0 = sqrt(c4/c3), rad/s: the phase portraits plot rate / ω0 against the angle."""
    _, _, _, c3, c4 = params.coefficients
    return float(np.sqrt(c4 / c3))


def blueprint(params: FurutaParams | None = None, dt: float = 1.0 / CONTROL_RATE_HZ) -> Any:
    """The viewer layout of a recording (a ``rerun.blueprint.Blueprint``).

    Time series (state, input, reward, handover mode) on the left; the two phase portraits, the
    3D rig (camera placed from the arm and pendulum lengths of ``params``) and the run summary
    on the right. The time panel plays the ``step`` timeline at 250 steps/s (real time at the
    default control rate).

    The input and reward plots have fixed y ranges (:func:`input_axis_range` from the voltage
    limit of ``params``, :func:`reward_axis_range` from the control period ``dt``): the viewer's
    automatic range starts at ±1 before the data has arrived and can stay there, which cut a
    swing-up's ±5 V off and drew the reward (at most 0.004) as a flat line. The state plot,
    whose range depends on the run, keeps the automatic one.
    """
    import rerun.blueprint as rrb

    p = params or FurutaParams()
    reach = p.Lr + p.Lp
    # Legends on the right, over the episode's settled end, not over the swing-up at its start.
    series = rrb.Vertical(
        rrb.TimeSeriesView(name="State", origin="/state", plot_legend="RightTop"),
        rrb.TimeSeriesView(
            name="Input (V)",
            origin="/input",
            axis_y=rrb.ScalarAxis(range=input_axis_range(p)),
            plot_legend="RightTop",
        ),
        rrb.Horizontal(
            rrb.TimeSeriesView(
                name="Reward",
                origin="/reward",
                axis_y=rrb.ScalarAxis(range=reward_axis_range(dt)),
                plot_legend="RightBottom",  # the reward of a held pendulum runs along the top
            ),
            rrb.TimeSeriesView(name="Handover mode", origin="/handover", contents="/handover/mode"),
        ),
        row_shares=[2, 1, 1],
    )
    w0 = f"{phase_rate_scale(p):.1f}"
    phase = rrb.Horizontal(
        rrb.Spatial2DView(
            name=f"Phase: α − π vs (dα/dt)/ω0, ω0 = {w0} rad/s",
            origin="/phase/alpha",
            visual_bounds=rrb.VisualBounds2D(x_range=(-np.pi, np.pi), y_range=(-3.2, 3.2)),
        ),
        rrb.Spatial2DView(
            name=f"Phase: θ vs (dθ/dt)/ω0, ω0 = {w0} rad/s",
            origin="/phase/theta",
            visual_bounds=rrb.VisualBounds2D(x_range=(-2.0, 2.0), y_range=(-1.5, 1.5)),
        ),
    )
    rig = rrb.Spatial3DView(
        name="Rig",
        origin="/rig",
        eye_controls=rrb.EyeControls3D(
            position=(1.3 * reach, -1.6 * reach, 0.9 * reach),
            look_target=(0.0, 0.0, -0.25 * reach),
            eye_up=(0.0, 0.0, 1.0),
        ),
    )
    side = rrb.Vertical(
        phase,
        rig,
        rrb.Tabs(
            rrb.TextDocumentView(name="Summary", origin="/summary"),
            rrb.TextLogView(name="Switches", origin="/handover/switch"),
            rrb.TimeSeriesView(name="Estimate", origin="/estimate"),
            rrb.TimeSeriesView(name="Latency (µs)", origin="/timing"),
        ),
        row_shares=[2, 2, 1.3],
    )
    return rrb.Blueprint(
        rrb.Horizontal(series, side, column_shares=[1, 1]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline="step", fps=250.0),  # real time at the default control rate
    )
