"""Outside faults on the hardware path end in one clear line and a zero command, never a traceback.

Each test drives the real emulator (`ctrlbox emulate` in a subprocess) the way it fails in use: it
dies mid-run, the link breaks under a write, the pendulum will not come to rest, a second emulator
is started on a live link.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time

import numpy as np
import pytest
from clitools import ctrlbox, ctrlbox_command, env_wide, one_line_error
from hwtools import EMULATOR_STALE, REALTIME, Rig

from ctrlbox import FurutaModel
from ctrlbox.loop import LoopConfig, run
from ctrlbox.registry import make_controller
from ctrlbox.targets.base import TargetConfig
from ctrlbox.tasks import get_task


def hw_run(rig: Rig, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return ctrlbox(
        "run", "-c", "lqr", "--task", "stabilize", "--target", "hw",
        "--port", str(rig.link_path), *args, timeout=timeout,
    )  # fmt: skip


def last_command_disables(rig: Rig) -> bool:
    received = [e for e in rig.events() if e[1] in ("command", "disable")]
    return bool(received) and received[-1][3] == 0.0 and received[-1][4] == 0


@pytest.mark.emulator_args("--initial", "upright")
def test_a_link_lost_under_a_write_is_a_clean_stop(emulator):
    """The write path: the port fails while a command is written (EIO of a vanished device)."""
    from ctrlbox.hw.target import HwTarget

    model = FurutaModel()
    task = get_task("stabilize")
    config = TargetConfig(
        options={"port": str(emulator.link_path), "zero": "device", "tlog": "none"}
    )
    target = HwTarget(model, task.dt, config)
    stream = target.link.stream
    real_write, writes = stream.write, [0]

    def failing_write(data):
        writes[0] += 1
        if writes[0] > 100:
            raise OSError(5, "Input/output error")
        return real_write(data)

    stream.write = failing_write
    try:
        result = run(
            target,
            make_controller("lqr", _ctx(model, task)),
            task,
            LoopConfig(horizon=1000),
        )
    finally:
        target.close()
    assert result.stop_reason is not None
    assert result.stop_reason.startswith("target stopped: link lost: [Errno 5]")
    assert result.episodes[0].terminated and 0 < result.episodes[0].steps < 1000


def _ctx(model, task):
    from ctrlbox.controllers import ControlContext

    return ControlContext(model=model, dt=task.dt, task=task.name)


@pytest.mark.emulator_args("--initial", "hanging", "--alpha-offset", "0.5")
def test_a_pendulum_that_is_not_at_rest_ends_the_run_with_one_line(emulator):
    p = hw_run(emulator, "--target-option", "rest_timeout=1")
    assert p.returncode == 1, p.stderr
    line = one_line_error(p.stderr)
    assert "did not come to rest within 1 s" in line and "--target-option zero=device" in line
    assert last_command_disables(emulator)  # the motor is zeroed on this exit path too


@pytest.mark.emulator_args("--initial", "hanging")
@pytest.mark.parametrize("zero", ["device", "rest"])
def test_stabilize_refuses_a_pendulum_that_is_not_upright(emulator, zero):
    """LQR cannot swing up: on a hanging pendulum the stabilize task stops before its first
    command, says what it saw and what to do, and the motor stays at zero."""
    p = hw_run(emulator, "--target-option", f"zero={zero}", "--duration", "1")
    assert p.returncode == 1, p.stderr
    line = one_line_error(p.stderr)
    assert "the pendulum is 180.0° from upright, outside the stabilize task's start" in line
    assert "put the pendulum upright" in line and "--task swingup" in line
    assert "--takeover-after" in line
    assert ("zero=device" in line) == (zero == "rest")  # zero=rest zeroes it hanging
    events = emulator.events()
    assert events and all(e[1] == "disable" and e[3] == 0.0 for e in events), events


@REALTIME
@pytest.mark.emulator_args("--initial", "hanging")
def test_stabilize_with_a_takeover_starts_hanging(emulator):
    """--takeover-after swings up first (its expert), so a hanging start is what it expects."""
    p = hw_run(emulator, "--takeover-after", "3", "--expert", "energy+lqr", "--duration", "1")
    assert p.returncode == 0, p.stderr
    assert "from upright" not in p.stderr
    assert [e for e in emulator.events() if e[1] == "command" and e[3] != 0.0]


def test_the_start_region_is_the_tasks_starts_plus_a_margin():
    from ctrlbox.tasks.furuta import STABILIZE_START, from_upright, start_region

    region = start_region("stabilize")
    assert region is not None and np.degrees(region) == pytest.approx(15.0)
    starts = get_task("stabilize").sample_start(np.random.default_rng(0), 1000)
    assert max(from_upright(a) for a in starts[:, 1]) <= STABILIZE_START < region
    assert start_region("swingup") is None
    assert from_upright(np.pi) == 0.0 and from_upright(3 * np.pi + 0.1) == pytest.approx(0.1)
    assert from_upright(0.0) == pytest.approx(np.pi) and from_upright(-0.1) == pytest.approx(
        np.pi - 0.1
    )


@REALTIME  # the host must be up within the emulator's 6 s: a loaded machine took longer once
@pytest.mark.emulator_args(
    "--initial", "hanging", "--alpha-offset", "0.5", "--disconnect-after", "6"
)
def test_the_emulator_dying_while_zeroing_is_a_clean_stop(emulator):
    """The read path: the device goes away before the episode starts (the reset)."""
    p = hw_run(emulator)
    assert p.returncode == 1, p.stderr
    line = one_line_error(p.stderr)
    assert "target stopped: link lost" in line or "no state from" in line


@pytest.mark.emulator_args("--initial", "upright")
def test_the_emulator_killed_mid_run_is_a_clean_stop(emulator):
    host = subprocess.Popen(
        ctrlbox_command(
            "run", "-c", "lqr", "--task", "stabilize", "--target", "hw", "--port",
            str(emulator.link_path), "--target-option", "zero=device", "--duration", "30",
        ),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env_wide(),
    )  # fmt: skip
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and len(emulator.events()) < 100:
        time.sleep(0.05)
    emulator.proc.kill()  # SIGKILL: no goodbye on the wire, the pty just vanishes
    _, err = host.communicate(timeout=30)
    assert host.returncode == 1, err
    assert "target stopped: " in one_line_error(err)


@REALTIME
def test_a_run_after_a_watchdog_trip_starts_cleanly(tmp_path):
    """A host that died tripped the watchdog; the next run's handshake clears the latched fault."""
    from ctrlbox.hw.link import Link

    rig = Rig(tmp_path, "--initial", "upright", "--watchdog-ms", "50")
    try:
        link = Link.open(str(rig.link_path))
        m = link.module
        link.send(m.MAVLink_heartbeat_message(0, 8, 0, 0, 4, 3))
        for seq in range(1, 20):
            link.send(m.MAVLink_furuta_command_message(seq, 0.0, 1))
            time.sleep(0.004)
        link.close()  # no disable: the watchdog trips
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not [e for e in rig.events() if e[1] == "watchdog"]:
            time.sleep(0.05)
        assert [e for e in rig.events() if e[1] == "watchdog"]
        time.sleep(1.2)  # past a 1 Hz repetition of the fault
        p = hw_run(rig, "--target-option", "zero=device", "--duration", "2", *EMULATOR_STALE)
        assert p.returncode == 0, p.stderr
        assert "device fault" not in p.stderr
    finally:
        rig.stop()


@REALTIME
@pytest.mark.emulator_args("--initial", "upright")
def test_a_second_emulator_on_a_live_link_is_refused(emulator):
    p = ctrlbox("emulate", "--link", str(emulator.link_path), timeout=30)
    assert p.returncode == 2, p.stderr
    line = one_line_error(p.stderr)
    assert f"{emulator.link_path} is the link of a running emulator" in line
    # The first emulator's link survived the second one's exit.
    assert emulator.link_path.is_symlink() and os.path.exists(emulator.link_path)
    p = hw_run(emulator, "--target-option", "zero=device", "--duration", "1", *EMULATOR_STALE)
    assert p.returncode == 0, p.stderr


def test_a_stale_link_is_taken_over(tmp_path):
    rig = Rig(tmp_path)
    rig.proc.send_signal(signal.SIGKILL)  # dies without removing its link
    rig.proc.communicate(timeout=10)
    assert rig.link_path.is_symlink()
    second = Rig(tmp_path)  # asserts the new link and its "listening on" line
    second.finish()


@pytest.mark.parametrize(
    ("option", "message"),
    [
        ("arm_limit=-1", "--target-option arm_limit (target 'hw') must be in (0, 3.14159], got -1"),
        ("arm_limit=nan", "--target-option arm_limit (target 'hw') must be a finite number"),
        ("zero=sideways", "--target-option zero (target 'hw') must be one of rest, device"),
        ("speed=3", "valid options: port, baud, tlog, zero, arm_limit, stale_periods"),
    ],
)
def test_hw_options_are_checked_before_the_port_is_opened(tmp_path, option, message):
    p = ctrlbox(
        "run", "-c", "lqr", "--target", "hw", "--port", str(tmp_path / "none"),
        "--target-option", option,
    )  # fmt: skip
    assert p.returncode == 2, p.stderr
    assert message in one_line_error(p.stderr)


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--arm-limit", "-1"], "--arm-limit must be in (0, 3.14159], got -1"),
        (["--stale-periods=0"], "--stale-periods must be in [1, 1000], got 0"),
        (["--zero", "sideways"], "--zero must be one of rest, device, got 'sideways'"),
        (["--speed", "3"], "no such option '--speed': not an option of target 'hw'"),
        (["--sensor-model"], "(its options: --port, --baud, --tlog, --zero, --arm-limit"),
        (["--stale-periods"], "--stale-periods needs a value"),
    ],
)
def test_the_hw_targets_options_are_flags_of_run_checked_before_the_port_is_opened(
    tmp_path, flags, message
):
    p = ctrlbox("run", "-c", "lqr", "--target", "hw", "--port", str(tmp_path / "none"), *flags)
    assert p.returncode == 2, p.stderr
    assert message in one_line_error(p.stderr)


def test_the_arm_limit_lives_in_one_place():
    """The core CLI no longer knows the hw target's options or their defaults."""
    from pathlib import Path

    import ctrlbox.cli
    from ctrlbox.hw.target import HwOptions

    source = Path(ctrlbox.cli.__file__).read_text()
    assert "1.8" not in source and "arm_limit" not in source.replace("arm_limit=RAD", "")
    assert np.isclose(HwOptions().arm_limit, 1.8)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--alpha-offset", "nan"], "--alpha-offset must be a finite number, got nan"),
        (["--delay-ms", "inf"], "--delay-ms must be a finite number, got inf"),
        (["--delay-ms", "-1"], "--delay-ms must be >= 0 ms, got -1"),
        (["--rate", "nan"], "--rate must be a finite number, got nan"),
        (["--rate", "0"], "--rate must be in (0, 10000] Hz, got 0"),
    ],
)
def test_emulator_numbers_are_checked(tmp_path, args, message):
    p = ctrlbox("emulate", "--link", str(tmp_path / "rig"), *args, timeout=60)
    assert p.returncode == 2, p.stderr
    assert message in one_line_error(p.stderr)
    assert not (tmp_path / "rig").exists()
