"""The pictures of a recording: `replay --plot` (matplotlib, no GPU) draws what was recorded, the
blueprint's input and reward plots span their signals' ranges, and `replay --screenshot` puts the
time cursor on the last step."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import viewer_deps
from clitools import ctrlbox, one_line_error

from ctrlbox.model.params import FurutaParams
from ctrlbox.recording import read_scalars, read_summary, read_text_log
from ctrlbox.recording.plot import PLOT_DPI, PLOT_SIZE_IN, break_at_wraps, plot_recording

DT = 1 / 250  # the Furuta tasks' control period
NAMES = ("theta", "alpha", "theta_dot", "alpha_dot")


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """`make demo`'s classical run."""
    rrd = tmp_path_factory.mktemp("rec") / "demo.rrd"
    p = ctrlbox("run", "-c", "energy", "--handover", "lqr", "--record", str(rrd))
    assert p.returncode == 0, p.stderr
    return rrd


@pytest.fixture(scope="module")
def two_episodes(tmp_path_factory) -> Path:
    rrd = tmp_path_factory.mktemp("rec2") / "two.rrd"
    args = ["-c", "energy", "--handover", "lqr", "--episodes", "2", "--duration", "2"]
    p = ctrlbox("run", *args, "--record", str(rrd))
    assert p.returncode == 0, p.stderr
    return rrd


# ------------------------------------------------------------------------------ --plot
def test_plot_writes_a_png_of_the_figure_size(recording, tmp_path):
    from PIL import Image

    png = tmp_path / "out" / "demo.png"  # the folder is made
    p = ctrlbox("replay", str(recording), "--plot", str(png))
    assert p.returncode == 0, p.stderr
    assert f"plot saved to {png}" in p.stderr
    image = Image.open(png)
    assert image.format == "PNG"
    assert image.size == (round(PLOT_SIZE_IN[0] * PLOT_DPI), round(PLOT_SIZE_IN[1] * PLOT_DPI))
    pixels = np.asarray(image.convert("RGB"))
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 100  # lines and text, not a blank
    assert sorted(q.name for q in png.parent.iterdir()) == ["demo.png"]  # no temporary left


def _lines(fig) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    return {
        line.get_gid(): (np.asarray(line.get_xdata(), float), np.asarray(line.get_ydata(), float))
        for ax in fig.axes
        for line in ax.get_lines()
        if line.get_gid()
    }


def test_the_plot_draws_the_recorded_series_per_episode(two_episodes, tmp_path):
    fig = plot_recording(two_episodes, tmp_path / "two.png")
    drawn = _lines(fig)
    # The episodes' lengths from the run's own summary; time from the step index and the period.
    lengths = [int(n) for n in read_summary(two_episodes)["steps"].strip("[]").split(",")]
    assert lengths == [500, 500]
    bounds = np.cumsum([0, *lengths])
    entities = [f"/state/{n}" for n in NAMES] + ["/input/command", "/input/voltage"]
    for entity in entities:
        steps, values = read_scalars(two_episodes, entity)
        assert steps.tolist() == list(range(bounds[-1]))
        name = entity.rsplit("/", 1)[1]
        for ep in range(2):
            x, y = drawn[f"{name}/{ep}"]
            rows = slice(bounds[ep], bounds[ep + 1])
            np.testing.assert_array_equal(y, values[rows])
            np.testing.assert_allclose(x, (steps[rows] - bounds[ep]) * DT, atol=1e-9)
    assert not any(gid.endswith("/2") for gid in drawn)  # no third episode


def test_the_phase_portrait_is_alpha_wrapped_and_broken_at_each_wrap(recording, tmp_path):
    fig = plot_recording(recording, tmp_path / "phase.png")
    x, y = _lines(fig)["phase/0"]
    _, alpha = read_scalars(recording, "/state/alpha")
    _, alpha_dot = read_scalars(recording, "/state/alpha_dot")
    gaps = np.isnan(x)
    assert np.array_equal(gaps, np.isnan(y))
    # α − π wrapped to (−π, π]: compared through cos and sin, so ±π need no convention.
    np.testing.assert_allclose(np.cos(x[~gaps]), np.cos(alpha - np.pi), atol=1e-12)
    np.testing.assert_allclose(np.sin(x[~gaps]), np.sin(alpha - np.pi), atol=1e-12)
    assert np.all(np.abs(x[~gaps]) <= np.pi)
    np.testing.assert_array_equal(y[~gaps], alpha_dot)
    # One break each time α passes the hanging position (a multiple of 2π), the wrap of α − π.
    crossings = np.count_nonzero(np.diff(np.floor(alpha / (2 * np.pi))))
    assert crossings >= 1  # the swing-up starts just off hanging and passes it
    assert gaps.sum() == crossings
    # Start (hanging) and end (upright) markers.
    start, end = _lines(fig)["phase-start/0"], _lines(fig)["phase-end/0"]
    assert abs(abs(start[0][0]) - np.pi) < 0.05 and abs(end[0][0]) < 0.05


def test_the_switch_is_marked_at_its_time(recording, tmp_path):
    fig = plot_recording(recording, tmp_path / "switch.png")
    ((step, text),) = read_text_log(recording)
    assert text == "energy→lqr"
    marks = [
        line.get_xdata()[0]
        for line in fig.axes[2].get_lines()
        if line.get_linestyle() == ":" and not line.get_gid()
    ]
    assert marks == [pytest.approx(step * DT)]


def test_break_at_wraps_puts_a_gap_only_at_jumps_over_pi():
    x, y = break_at_wraps(np.array([3.0, 3.1, -3.1, -3.0, 0.0]), np.array([1.0, 2, 3, 4, 5]))
    assert np.isnan(x).tolist() == [False, False, True, False, False, False]
    assert np.isnan(y).tolist() == np.isnan(x).tolist()
    np.testing.assert_array_equal(x[~np.isnan(x)], [3.0, 3.1, -3.1, -3.0, 0.0])
    with pytest.raises(ValueError, match="differ in shape"):
        break_at_wraps(np.zeros(3), np.zeros(2))


@pytest.mark.parametrize(
    ("out", "code", "says"),
    [
        ("run.jpg", 2, "--plot needs a .png path, got"),
        ("file/run.png", 1, "is a file, not a folder"),
    ],
)
def test_plot_output_errors_are_one_line(recording, tmp_path, out, code, says):
    (tmp_path / "file").write_text("a file where a folder should be")
    p = ctrlbox("replay", str(recording), "--plot", str(tmp_path / out))
    assert p.returncode == code, p.stderr
    assert says in one_line_error(p)
    assert sorted(q.name for q in tmp_path.iterdir()) == ["file"]


def test_plot_into_a_folder_without_write_permission(recording, tmp_path):
    import os

    if os.geteuid() == 0:
        pytest.skip("root writes into any folder")
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    p = ctrlbox("replay", str(recording), "--plot", str(locked / "run.png"))
    assert p.returncode == 1
    assert "is not writable" in one_line_error(p)


def test_plot_of_a_missing_or_damaged_recording_is_one_line(recording, tmp_path):
    png = tmp_path / "x.png"
    p = ctrlbox("replay", str(tmp_path / "nothing.rrd"), "--plot", str(png))
    assert p.returncode == 2 and "no recording at" in one_line_error(p)
    cut = tmp_path / "cut.rrd"
    data = recording.read_bytes()
    cut.write_bytes(data[: len(data) // 2])  # a run killed mid-write
    p = ctrlbox("replay", str(cut), "--plot", str(png))
    assert p.returncode == 2 and "not a readable Rerun recording" in one_line_error(p)
    junk = tmp_path / "junk.rrd"
    junk.write_bytes(b"not a recording at all")
    p = ctrlbox("replay", str(junk), "--plot", str(png))
    assert p.returncode == 2 and "not a readable Rerun recording" in one_line_error(p)
    assert not png.exists()
    p = ctrlbox("replay", str(recording), "--plot", str(png), "--web")
    assert p.returncode == 2 and "choose one of" in one_line_error(p)


# ----------------------------------------------------------------- the blueprint's axis ranges
def _axis_ranges(rrd: Path) -> dict[str, tuple[float, float] | None]:
    """Time series view name -> its y range in the recording's blueprint (None: automatic)."""
    from rerun.chunk import RrdReader

    reader = RrdReader(rrd)
    names, ranges = {}, {}
    for chunk in reader.stream(store=reader.blueprints()[0]):
        batch = chunk.to_record_batch()
        path = chunk.entity_path
        columns = batch.schema.names
        kind = "ViewBlueprint:class_identifier"
        if kind in columns and batch.column(kind).to_pylist()[-1] == ["TimeSeries"]:
            names[path] = batch.column("ViewBlueprint:display_name").to_pylist()[-1][0]
        if "ScalarAxis:range" in columns:
            ranges[path.rsplit("/", 1)[0]] = tuple(
                batch.column("ScalarAxis:range").to_pylist()[-1][0]
            )
    return {name: ranges.get(path) for path, name in names.items()}


def test_input_and_reward_axes_span_their_signals(recording):
    axes = _axis_ranges(recording)
    low, high = axes["Input (V)"]
    _, applied = read_scalars(recording, "/input/voltage")
    _, command = read_scalars(recording, "/input/command")
    assert np.max(np.abs(applied)) == pytest.approx(FurutaParams().voltage_limit)  # it saturated
    assert low <= command.min() and command.max() <= high  # the swing-up's commands all show
    assert high == -low and high <= 1.5 * FurutaParams().voltage_limit  # and fill the plot
    r_low, r_high = axes["Reward"]
    _, reward = read_scalars(recording, "/reward")
    assert r_low <= 0 <= reward.min() and reward.max() <= r_high
    assert reward.max() >= 0.9 * r_high  # the held pendulum's 0.004 near the top, not a flat line
    assert axes["State"] is None  # the state keeps the automatic range


def test_the_input_axis_follows_the_rigs_voltage_limit(tmp_path):
    from ctrlbox.recording import Recorder

    rrd = tmp_path / "twelve.rrd"
    with Recorder(rrd, params=FurutaParams(voltage_limit=12.0)):
        pass
    assert _axis_ranges(rrd)["Input (V)"] == pytest.approx((-14.4, 14.4))


# ------------------------------------------------------------------------------ --screenshot
def test_the_screenshot_puts_the_time_cursor_on_the_last_step(recording, tmp_path):
    found, why = viewer_deps.vulkan()
    if not found:
        pytest.skip(f"{why}: {viewer_deps.HINT}")
    from PIL import Image

    from ctrlbox.recording import render_screenshot

    png = tmp_path / "shot.png"
    cursor = render_screenshot(recording, png)
    steps, _ = read_scalars(recording, "/state/alpha")
    assert cursor == steps[-1] == 1499  # as the viewer reports it, not as we asked
    image = np.asarray(Image.open(png).convert("RGB"))
    assert image.shape[0] >= 400 and image.shape[1] >= 700
    # The data had arrived: an empty layout (panels, no curves) has under ~1200 colours.
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 2000
    assert sorted(q.name for q in tmp_path.iterdir()) == ["shot.png"]
