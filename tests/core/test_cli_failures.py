"""Every failure a user can cause ends in one clear line and the documented exit code.

Run as a user runs the command (a subprocess); "no traceback" is checked on stderr.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest
import viewer_deps
from clitools import ctrlbox, ctrlbox_command, one_line_error


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["-o", "R=nan"], "option 'R' of controller 'lqr' must be a finite number, got nan"),
        (["-o", "R=inf"], "option 'R' of controller 'lqr' must be a finite number, got inf"),
        (["-o", "R=-1"], "option 'R' of controller 'lqr' must be > 0"),
        (["-o", "Q=1,nan,1,1"], "option 'Q' of controller 'lqr' must be a finite number"),
        (["--sensor-model", "--sensor-noise", "inf"], "--sensor-noise must be a finite number"),
        (["--target-return", "nan"], "--target-return must be a finite number"),
        (["--duration", "inf"], "--duration must be a finite number"),
        (["--takeover-after", "nan"], "--takeover-after must be a finite number"),
        (["--handover", "pd", "--handover-angle", "nan"], "--handover-angle must be a finite"),
        (["--handover", "pd", "--handover-angle", "-5"], "--handover-angle must be in (0, 180)"),
        (["--handover", "pd", "--handover-angle", "180"], "--handover-angle must be in (0, 180)"),
        (["--sensor-model", "--sensor-latency", "1000000000"], "--sensor-latency must be in"),
    ],
)
def test_every_number_is_checked_where_it_is_parsed(args, message):
    p = ctrlbox("run", "-c", "lqr", "--task", "stabilize", *args)
    assert p.returncode == 2, p.stderr
    assert message in one_line_error(p)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--episodes", "1000000000"], "at most 12,774 episodes of this length"),
        (["--duration", "1e9"], "an episode holds at most"),
        (["--episodes", "100000", "--batch-size", "1000"], "do not fit in one run's memory"),
    ],
)
def test_runs_too_large_for_memory_are_refused_up_front_with_the_limit(args, message):
    p = ctrlbox("run", "-c", "lqr", "--task", "stabilize", *args, timeout=60)
    assert p.returncode == 2, p.stderr
    assert message in one_line_error(p)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--target-option", "zero=device"], "unknown option 'zero' for target 'sim'; valid "),
        (["--zero", "device"], "no such option '--zero': not an option of target 'sim'"),
        (["--target-option", "zero"], "--target-option expects KEY=VALUE"),
    ],
)
def test_target_options_belong_to_the_target(args, message):
    p = ctrlbox("run", "-c", "lqr", "--task", "stabilize", *args)
    assert p.returncode == 2
    assert message in one_line_error(p)


def _click_command(name: str):
    from importlib.metadata import entry_points

    import typer
    from typer.main import get_command

    from ctrlbox.cli import app

    core = get_command(app).commands  # type: ignore[attr-defined]
    if name in core:
        return core[name]
    (ep,) = [ep for ep in entry_points(group="ctrlbox.commands") if ep.name == name]
    single = typer.Typer(add_completion=False)
    single.command(name=name)(ep.load())
    return get_command(single)


@pytest.mark.parametrize("name", ["run", "replay", "emulate", "collect", "train", "export"])
def test_help_at_80_columns_shows_every_option_name_whole(name):
    command = _click_command(name)
    p = subprocess.run(
        ctrlbox_command(name, "--help"),
        capture_output=True,
        text=True,
        env={**os.environ, "COLUMNS": "80"},
        timeout=60,
    )
    assert p.returncode == 0, p.stderr
    assert max(map(len, p.stdout.splitlines())) <= 80
    for param in command.params:
        for flag in param.opts:
            if flag.startswith("--"):
                assert flag in p.stdout, f"{flag} is cut or missing in `{name} --help`"


def test_messages_to_a_pipe_are_not_wrapped_mid_line():
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}
    p = subprocess.run(
        ctrlbox_command("run", "-c", "lqr", "--task", "stabilize", "--episodes", "1000000000"),
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert p.returncode == 2
    line = one_line_error(p)
    assert len(line) > 120 and line.endswith("several runs")  # whole, past rich's 80 columns


def _mount_small_disk(where: Path) -> bool:
    where.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(where)], capture_output=True
    )
    return done.returncode == 0


def test_a_full_disk_while_recording_keeps_the_summary_and_removes_the_part_file(tmp_path):
    disk = tmp_path / "small"
    if not _mount_small_disk(disk):
        pytest.skip("needs root to mount a 256 KiB tmpfs as a full disk")
    try:
        rrd = disk / "run.rrd"
        args = ["-c", "energy", "--handover", "lqr", "--episodes", "3", "--json"]
        p = ctrlbox("run", *args, "--record", str(rrd))
        assert p.returncode == 1, p.stderr
        line = one_line_error(p)
        assert f"recording {rrd} not saved: the disk holding {disk} is full" in line
        assert "the partial file was removed" in line
        assert p.stdout.strip().splitlines()[-1].startswith("{")  # the run's summary survived
        assert "return (mean ± std)" in p.stderr
        assert list(disk.iterdir()) == []  # no .part left behind, nothing under the name
    finally:
        subprocess.run(["umount", str(disk)], check=False)


def _headless_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    return {**env, "COLUMNS": "200"}


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    rrd = tmp_path_factory.mktemp("rec") / "run.rrd"
    p = ctrlbox("run", "-c", "energy", "--handover", "lqr", "--record", str(rrd))
    assert p.returncode == 0, p.stderr
    return rrd


def test_replay_without_a_display_says_so_and_offers_the_ways_out(recording):
    p = subprocess.run(
        ctrlbox_command("replay", str(recording)),
        capture_output=True,
        text=True,
        env=_headless_env(),
        timeout=60,
    )
    assert p.returncode == 1, p.stderr
    line = one_line_error(p)
    assert "no display here" in line
    for way in ("--web", "--save PATH.rrd", "--screenshot PATH.png"):
        assert way in line


def test_replay_save_copies_a_readable_recording(recording, tmp_path):
    from ctrlbox.recording import read_scalars

    out = tmp_path / "copy.rrd"
    p = ctrlbox("replay", str(recording), "--save", str(out))
    assert p.returncode == 0, p.stderr
    assert read_scalars(out, "/state/alpha")[1].tolist() == (
        read_scalars(recording, "/state/alpha")[1].tolist()
    )
    p = ctrlbox("replay", str(recording), "--save", str(tmp_path / "x.png"))
    assert p.returncode == 2 and "--save needs a .rrd path" in one_line_error(p)


def test_replay_screenshot_renders_the_laid_out_recording_headless(recording, tmp_path):
    found, why = viewer_deps.vulkan()
    if not found:
        pytest.skip(f"{why}: {viewer_deps.HINT}")
    import numpy as np
    from PIL import Image

    png = tmp_path / "shot.png"
    p = subprocess.run(
        ctrlbox_command("replay", str(recording), "--screenshot", str(png)),
        capture_output=True,
        text=True,
        env=_headless_env(),
        timeout=300,
    )
    assert p.returncode == 0, p.stderr
    image = np.asarray(Image.open(png).convert("RGB"), dtype=float)
    assert image.shape[0] >= 400 and image.shape[1] >= 700
    # A laid-out recording is no blank frame: many distinct colours (plots, the 3D rig, text).
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 200


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (("run", "-c", "lqr", "--bogus"), "no such option '--bogus'"),
        (("eval", "--bogus"), "Missing option '--controller'"),
        (("eval", "-c", "lqr", "--bogus"), "no such option '--bogus'"),
        (("run", "--episodes", "x"), "Invalid value for '--episodes'"),
        (("grid", "run", "experiments/paper.toml", "--workers", "0"), "'--workers'"),
        (("grid", "run"), "Missing argument 'file'"),
        (("nosuch",), "valid commands: run, eval"),
    ],
)
def test_option_errors_are_one_line_not_a_usage_block(args, says):
    p = ctrlbox(*args)
    assert p.returncode == 2, p.stderr
    line = one_line_error(p)
    assert says in line and "--help'" in line
    assert "Usage:" not in p.stderr and "Try '" not in p.stderr


def test_an_unknown_top_level_command_lists_the_plugin_commands_too():
    line = one_line_error(ctrlbox("nosuch"))
    for name in ("grid", "train", "emulate", "report"):
        assert name in line
