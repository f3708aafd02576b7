"""A recording as a plain matplotlib figure (``ctrlbox replay RUN.rrd --plot RUN.png``), for
machines without a GPU or Vulkan, where the viewer's screenshot cannot render.

Four panels: the angles θ, α and the rates dθ/dt, dα/dt against time within the episode, the
command and the voltage that reached the motor against time, and the α phase portrait (α − π
wrapped to (−π, π], so upright is 0 and hanging ±π, against dα/dt), its line broken where the
angle wraps. One
line per episode; handover switches are dotted vertical lines. Every data line carries a ``gid``
(``"alpha/0"``: entity and episode) so a test can find what was drawn.

matplotlib is imported inside the functions (it comes with the ``analysis`` extra); the figure is
built on ``matplotlib.figure.Figure`` with the Agg canvas, without pyplot's global state.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np

from ctrlbox.recording.reader import (
    ReplayError,
    read_scalar_rows,
    read_summary,
    read_text_log,
    writable_output,
)
from ctrlbox.recording.writer import wrap_upright

PLOT_ENTITIES = (
    "/state/theta",
    "/state/alpha",
    "/state/theta_dot",
    "/state/alpha_dot",
    "/input/command",
    "/input/voltage",
)
PLOT_DPI = 110
PLOT_SIZE_IN = (12.0, 7.5)  # 1320 x 825 pixels at PLOT_DPI
NO_MATPLOTLIB = (
    "--plot needs matplotlib, which is not installed: pip install matplotlib "
    "(or the analysis extra: pip install -e '.[analysis]')"
)


def break_at_wraps(angle: np.ndarray, other: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``angle`` and its partner ``other`` with a NaN put between two samples where the angle
    jumps by more than π (a wrap from +π to −π): matplotlib then breaks the line there instead of
    drawing it across the panel."""
    angle = np.asarray(angle, dtype=float)
    other = np.asarray(other, dtype=float)
    if angle.shape != other.shape:
        raise ValueError(f"angle {angle.shape} and its partner {other.shape} differ in shape")
    jumps = np.flatnonzero(np.abs(np.diff(angle)) > np.pi) + 1
    return np.insert(angle, jumps, np.nan), np.insert(other, jumps, np.nan)


def recording_series(path: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """The rows :func:`plot_recording` draws: entity -> ``read_scalar_rows`` (step, time,
    episode, value). ValueError when the recording lacks one of :data:`PLOT_ENTITIES`."""
    series = {entity: read_scalar_rows(path, entity) for entity in PLOT_ENTITIES}
    steps = series["/state/alpha"]["step"]
    for entity, rows in series.items():
        if not np.array_equal(rows["step"], steps):
            raise ValueError(f"{path}: {entity} is not logged at the steps of /state/alpha")
    return series


def _title(path: Path, summary: dict[str, str], episodes: int) -> str:
    what = summary.get("controller")
    if not what:
        return f"{path.name}: {episodes} episode(s)"
    title = f"{path.name}: {what} on {summary.get('target', '?')}, task {summary.get('task', '?')}"
    try:
        mean = float(summary.get("return_mean", "nan"))
    except ValueError:
        mean = float("nan")
    return title + (f", return {mean:.3f}" if np.isfinite(mean) else "") + f", {episodes} ep."


def plot_recording(path: str | Path, out: str | Path) -> Any:
    """Draw the recording ``path`` into the PNG ``out`` (written atomically); return the figure.

    Raises ValueError for a missing or unreadable recording (or one without the plotted
    entities), :class:`ReplayError` when matplotlib is missing or ``out`` cannot be written.
    """
    from ctrlbox.atomic import write_bytes

    path, out = Path(path), Path(out)
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise ReplayError(NO_MATPLOTLIB) from None
    series = recording_series(path)
    summary = read_summary(path)
    try:
        switches = read_text_log(path, "/handover/switch")
    except ValueError:  # a run without a handover has no switches
        switches = []
    out = writable_output(out)

    fig = Figure(figsize=PLOT_SIZE_IN, dpi=PLOT_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(3, 2, width_ratios=(1.6, 1.0))
    ax_angle = fig.add_subplot(grid[0, 0])
    ax_rate = fig.add_subplot(grid[1, 0], sharex=ax_angle)
    ax_input = fig.add_subplot(grid[2, 0], sharex=ax_angle)
    ax_phase = fig.add_subplot(grid[:, 1])

    episode = series["/state/alpha"]["episode"]
    episodes = list(dict.fromkeys(episode.tolist()))  # in order of appearance
    fade = 1.0 if len(episodes) == 1 else max(0.25, 1.0 / np.sqrt(len(episodes)))
    panels = (
        (ax_angle, "/state/theta", "θ", "tab:orange"),
        (ax_angle, "/state/alpha", "α", "tab:blue"),
        (ax_rate, "/state/theta_dot", "dθ/dt", "tab:orange"),
        (ax_rate, "/state/alpha_dot", "dα/dt", "tab:blue"),
        (ax_input, "/input/command", "command", "tab:red"),
        (ax_input, "/input/voltage", "applied", "tab:purple"),
    )
    for k, ep in enumerate(episodes):
        rows = episode == ep
        for ax, entity, label, colour in panels:
            data = series[entity]
            ax.plot(
                data["time"][rows], data["value"][rows], color=colour, lw=1.0, alpha=fade,
                label=label if k == 0 else None, gid=f"{entity.rsplit('/', 1)[1]}/{ep}",
            )  # fmt: skip
        angle = wrap_upright(series["/state/alpha"]["value"][rows])
        rate = series["/state/alpha_dot"]["value"][rows]
        x, y = break_at_wraps(angle, rate)
        ax_phase.plot(x, y, color="tab:blue", lw=0.9, alpha=fade, gid=f"phase/{ep}")
        ax_phase.plot(angle[:1], rate[:1], "o", color="tab:green", ms=5, gid=f"phase-start/{ep}",
                      label="start" if k == 0 else None)  # fmt: skip
        ax_phase.plot(angle[-1:], rate[-1:], "s", color="tab:red", ms=5, gid=f"phase-end/{ep}",
                      label="end" if k == 0 else None)  # fmt: skip

    step_time = dict(zip(series["/state/alpha"]["step"].tolist(),
                         series["/state/alpha"]["time"].tolist(), strict=True))  # fmt: skip
    for n, (step, text) in enumerate(switches):
        if step not in step_time:
            continue
        for ax in (ax_angle, ax_rate, ax_input):
            label = f"switch ({text})" if n == 0 and ax is ax_input else None
            ax.axvline(step_time[step], color="0.4", ls=":", lw=1.0, label=label)

    for level in (-np.pi, np.pi):
        ax_angle.axhline(level, color="0.6", lw=0.6, ls="--")
    ax_angle.set_ylabel("angle (rad)\n(α = ±π upright)")
    ax_rate.set_ylabel("rate (rad/s)")
    ax_input.set_ylabel("voltage (V)")
    ax_input.set_xlabel("time in the episode (s)")
    ax_phase.set_xlabel("α − π, wrapped (rad): 0 upright, ±π hanging")
    ax_phase.set_ylabel("dα/dt (rad/s)")
    ax_phase.set_xlim(-1.05 * np.pi, 1.05 * np.pi)  # the start, hanging at ±π, whole
    for level in (-np.pi, np.pi):
        ax_phase.axvline(level, color="0.6", lw=0.6, ls="--")
    ax_phase.set_title("α phase portrait", fontsize=10)
    for ax in (ax_angle, ax_rate, ax_input, ax_phase):
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    fig.suptitle(_title(path, summary, len(episodes)), fontsize=11)

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    try:
        write_bytes(out, buffer.getvalue())
    except OSError as exc:
        raise ReplayError(f"cannot write {out}: {exc.strerror or exc}") from None
    return fig
