"""A loaded host: the stale-state limit against the device's watchdog, what a stale stop says, and
a loop that does not keep up with real time (its share of slow steps, the learned fast path).

The stalls are made on purpose (SIGSTOP of the emulator or the bench, a controller that sleeps
longer than the period, a monkeypatched step time), so the checks do not wait for a busy machine.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import time

import numpy as np
import pytest
from clitools import ctrlbox_command, env_wide, one_line_error
from hwtools import REALTIME, Rig, cmdline, descendants, firmware_tools_missing
from slowcontroller import Sleepy

from ctrlbox import FurutaModel
from ctrlbox.controllers import ControlContext
from ctrlbox.controllers.base import ControllerError
from ctrlbox.hw.commands import FIRMWARE_DIR
from ctrlbox.hw.emulator_config import DEFAULT_WATCHDOG_MS
from ctrlbox.hw.target import DEFAULT_STALE_PERIODS, HwOptions, stale_limit
from ctrlbox.loop import fit_realtime
from ctrlbox.tasks import get_task

TASK = get_task("stabilize")
DT = TASK.dt


def makefile_default(name: str) -> int:
    """A build setting's default in hw/firmware/Makefile (``NAME ?= value``)."""
    text = (FIRMWARE_DIR / "Makefile").read_text()
    return int(re.search(rf"^{name} \?= (\d+)$", text, re.M).group(1))


# ---------------------------------------------------------------------------- the limit
def test_the_default_stale_limit_is_inside_the_emulators_watchdog():
    """The host notices a silence a period before the device's watchdog trips, so it stops and
    says why itself: `ctrlbox emulate` (and --mcu, built with its --watchdog-ms) at 250 Hz."""
    from ctrlbox.hw.commands import emulate
    from ctrlbox.hw.emulator_config import EmulatorConfig

    assert HwOptions().stale_periods == DEFAULT_STALE_PERIODS
    rate = EmulatorConfig().rate_hz
    assert 1 / rate == pytest.approx(DT)
    assert emulate.__defaults__ is not None and DEFAULT_WATCHDOG_MS in emulate.__defaults__
    assert (DEFAULT_STALE_PERIODS + 1) * DT * 1e3 <= DEFAULT_WATCHDOG_MS
    assert stale_limit(DEFAULT_STALE_PERIODS, DT, DEFAULT_WATCHDOG_MS) == DEFAULT_STALE_PERIODS


def test_against_a_stricter_watchdog_the_limit_in_use_stays_a_period_below_it():
    """The firmware as flashed (Makefile's WATCHDOG_MS, 50 ms) and any other watchdog."""
    rate, watchdog = makefile_default("RATE_HZ"), makefile_default("WATCHDOG_MS")
    used = stale_limit(DEFAULT_STALE_PERIODS, 1 / rate, watchdog)
    assert (used + 1) * 1e3 / rate <= watchdog + 1e-9
    for ms in (5, 8, 9, 20, 50, 100, 250, 1000, 65535):
        for periods in (1, 5, 25, 50, 1000):
            got = stale_limit(periods, DT, ms)
            assert 1 <= got <= periods
            assert got == 1 or (got + 1) * DT * 1e3 <= ms + 1e-9
            assert got == periods or (got + 2) * DT * 1e3 > ms  # the most that fits


# ---------------------------------------------------------------------------- stale stops


def host(rig: Rig, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        ctrlbox_command(
            "run", "-c", "lqr", "--task", "stabilize", "--target", "hw", "--port",
            str(rig.link_path), "--target-option", "zero=device", "--target-option", "tlog=none",
            "--duration", "30", *extra,
        ),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env_wide(),
    )  # fmt: skip


def stall(pid: int, seconds: float, commands: int, rig: Rig) -> None:
    """Once the host has sent ``commands`` commands, stop ``pid`` for ``seconds``."""
    deadline = time.monotonic() + 30
    while sum(e[1] in ("command", "rx") for e in rig.events()) < commands:
        assert time.monotonic() < deadline, "the host never commanded"
        time.sleep(0.02)
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        os.kill(pid, signal.SIGCONT)


def last_command_disables(rig: Rig) -> bool:
    received = [e for e in rig.events() if e[1] in ("command", "disable")]
    return bool(received) and received[-1][3] == 0.0 and received[-1][4] == 0


@REALTIME
@pytest.mark.emulator_args("--initial", "upright")
def test_an_emulator_that_stalls_is_named_as_behind_real_time(emulator):
    """Stopped 150 ms, past the host's 40 ms: its late states, flagged BEHIND, explain it."""
    run_ = host(emulator, "--target-option", "stale_periods=10")
    stall(emulator.proc.pid, 0.15, 200, emulator)
    _, err = run_.communicate(timeout=30)
    assert run_.returncode == 1, err
    line = one_line_error(err)
    assert "for 10 periods (40 ms): the device fell behind real time" in line, line
    assert "--target-option stale_periods=N (now 10 = 40 ms" in line
    assert "below the device's 250 ms watchdog" in line
    assert last_command_disables(emulator)


@REALTIME
@pytest.mark.emulator_args("--initial", "upright")
def test_an_emulator_that_goes_silent_is_a_lost_link_and_names_the_option(emulator):
    run_ = host(emulator, "--target-option", "stale_periods=10")
    stall(emulator.proc.pid, 2.0, 200, emulator)  # past the limit and the look for late states
    _, err = run_.communicate(timeout=30)
    assert run_.returncode == 1, err
    line = one_line_error(err)
    assert "for 10 periods (40 ms): link or device lost" in line, line
    assert "--target-option stale_periods=N (now 10 = 40 ms" in line


@REALTIME
@pytest.mark.emulator_args("--initial", "upright", "--watchdog-ms", "50")
def test_a_limit_past_the_devices_watchdog_is_shortened_and_said(emulator):
    p = subprocess.run(
        ctrlbox_command(
            "run", "-c", "lqr", "--task", "stabilize", "--target", "hw", "--port",
            str(emulator.link_path), "--target-option", "zero=device", "--target-option",
            "tlog=none", "--target-option", "stale_periods=25", "--duration", "1", "--json",
        ),
        capture_output=True, text=True, env=env_wide(), timeout=60,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert "note: stale_periods=25 (100 ms) is not a period below the device's 50 ms" in p.stderr
    assert "stops after 11 periods (44 ms)" in p.stderr
    assert json.loads(p.stdout.splitlines()[-1])["target_stats"]["stale_periods"] == 11


@pytest.fixture(scope="module")
def mcu_tools() -> None:
    missing = firmware_tools_missing()
    if missing:
        pytest.skip(f"firmware tools not available ({missing}): make -C hw/firmware deps")


@REALTIME
@pytest.mark.usefixtures("mcu_tools")
def test_a_stalled_mcu_bench_says_so_in_its_states_stats_and_stderr(tmp_path):
    stats_path = tmp_path / "stats.json"
    rig = Rig(tmp_path, "--mcu", "--initial", "upright", "--mcu-stats", str(stats_path))
    try:
        bench = next(pid for pid in descendants(rig.proc.pid) if "/bench " in cmdline(pid))
        run_ = host(rig, "--baud", "1000000", "--target-option", "stale_periods=10")
        stall(bench, 0.15, 200, rig)
        _, err = run_.communicate(timeout=30)
    finally:
        bench_err = rig.finish()
    assert run_.returncode == 1, err
    line = one_line_error(err)
    assert "the device fell behind real time" in line, line
    assert "--target-option stale_periods=N" in line
    stats = json.loads(stats_path.read_text())
    assert stats["realtime_behind_spells"] >= 1 and stats["realtime_lag_max_us"] >= 100_000
    assert stats["behind_flag"] == 0  # it caught up, and cleared the flag
    behind_lines = [x for x in bench_err.splitlines() if "fell behind real time" in x]
    # Rate-limited: one per 5 s window at most (and the last part's at exit); ~10 s ran.
    assert 1 <= len(behind_lines) <= 3, bench_err
    assert "by up to" in behind_lines[0] and "tick period is 4.0 ms" in behind_lines[0]


# ---------------------------------------------------------------------------- keeping up
@REALTIME
@pytest.mark.emulator_args("--initial", "upright")
def test_a_slow_controller_on_the_rig_warns_in_the_summary_and_the_json(emulator, monkeypatch):
    """Through `ctrlbox run --target hw` in this process, the controller swapped for Sleepy."""
    from typer.testing import CliRunner

    import ctrlbox.registry
    import ctrlbox.tasks
    from ctrlbox.cli import app

    real = ctrlbox.registry.make_controller
    real_check = ctrlbox.tasks.check_controller
    monkeypatch.setattr(
        ctrlbox.tasks,
        "check_controller",
        lambda name, task: None if name == "sleepy" else real_check(name, task),
    )
    monkeypatch.setattr(
        ctrlbox.registry,
        "make_controller",
        lambda name, ctx, **o: Sleepy(1.5 * DT) if name == "sleepy" else real(name, ctx, **o),
    )
    r = CliRunner().invoke(app, [
        "run", "-c", "sleepy", "--task", "stabilize", "--target", "hw", "--port",
        str(emulator.link_path), "--target-option", "zero=device", "--target-option",
        "tlog=none", "--target-option", "stale_periods=25", "--duration", "0.4", "--json",
    ])  # fmt: skip
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["compute_over_period"] > 0.9
    warnings = [x for x in r.stderr.splitlines() if x.startswith("warning:")]
    assert len(warnings) == 1 and "computed longer than the 4 ms period" in warnings[0]
    assert "steps with compute > period" in r.stderr  # the summary table's row


@REALTIME
def test_a_quick_run_carries_the_share_in_its_json_and_warns_of_nothing():
    from clitools import ctrlbox

    p = ctrlbox("run", "-c", "lqr", "--task", "stabilize", "--duration", "1", "--realtime",
                "--json")  # fmt: skip
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout.splitlines()[-1])
    assert 0.0 <= summary["compute_over_period"] < 0.01
    assert "warning:" not in p.stderr


# ---------------------------------------------------------------------------- learned
def learned(kind: str, monkeypatch, window: tuple, stream: tuple, **options):
    """A shipped learned policy whose step time is monkeypatched: (wall time, compute) in µs of
    the window step, and of DLSTM's streaming step."""
    from ctrlbox.learned.controller import LearnedController
    from ctrlbox.registry import make_controller

    def timed(self, x, n):
        for _ in range(n):
            self(x)
        wall, compute = stream if self.streaming else window
        return np.full(n, float(wall)), np.full(n, float(compute))

    monkeypatch.setattr(LearnedController, "_time_steps", timed)
    ctx = ControlContext(model=FurutaModel(), dt=DT, task="stabilize")
    return make_controller(kind, ctx, checkpoint=f"pretrained:stabilize-{kind}", **options)


def test_a_dlstm_too_slow_for_the_rig_switches_to_streaming_and_says_so(monkeypatch):
    ctrl = learned("dlstm", monkeypatch, window=(9000, 9000), stream=(1500, 1500))
    assert not ctrl.streaming  # the shipped DLSTM runs its window by default
    notes = fit_realtime(ctrl, DT)
    assert ctrl.streaming and len(notes) == 1
    assert notes[0].startswith(
        "note: dlstm's window step took p99 9.0 ms at the start (9.0 ms computing), over the 4 ms"
    )
    assert "running its streaming step instead (p99 1.5 ms computing" in notes[0]
    assert "busy" not in notes[0]
    u = ctrl(np.array([[0.0, math.pi, 0.0, 0.0]]))  # and it runs
    assert u.shape == (1,) and np.isfinite(u).all()


def test_a_step_slowed_by_a_busy_machine_runs_and_says_so(monkeypatch):
    """Its compute fits the period, its wall time does not: a note, and the fast path if any."""
    ctrl = learned("dt", monkeypatch, window=(9000, 2000), stream=(9000, 2000))
    (note,) = fit_realtime(ctrl, DT)
    assert "dt's window step took p99 9.0 ms at the start (2.0 ms computing)" in note
    assert "the machine is busy, expect late steps" in note
    ctrl = learned("dlstm", monkeypatch, window=(9000, 3000), stream=(6000, 500))
    (note,) = fit_realtime(ctrl, DT)
    assert ctrl.streaming and "running its streaming step instead (p99 0.5 ms" in note
    assert "the machine is busy (p99 6.0 ms of wall time)" in note


def test_a_learned_policy_too_slow_for_the_rig_is_refused_naming_the_fix(monkeypatch):
    ctrl = learned("dlstm", monkeypatch, window=(9000, 9000), stream=(6000, 6000))
    with pytest.raises(ControllerError, match=r"streaming step computes for p99 6\.0 ms.*onnx"):
        fit_realtime(ctrl, DT)
    ctrl = learned("dlstm", monkeypatch, window=(9000, 9000), stream=(1500, 1500),
                   streaming="false")  # fmt: skip
    with pytest.raises(ControllerError, match=r"window step took p99 9\.0 ms.*streaming=true"):
        fit_realtime(ctrl, DT)
    assert not ctrl.streaming  # asked for the window: not switched behind the user's back
    ctrl = learned("dt", monkeypatch, window=(9000, 9000), stream=(9000, 9000))
    with pytest.raises(ControllerError) as info:
        fit_realtime(ctrl, DT)
    assert "dt's window step took p99 9.0 ms" in str(info.value)
    assert "-o runtime=onnx" in str(info.value) and "streaming" not in str(info.value)
    fast = learned("dt", monkeypatch, window=(1000, 1000), stream=(1000, 1000))
    assert fit_realtime(fast, DT) == []


def test_run_on_the_rig_refuses_a_slow_learned_policy_before_connecting(monkeypatch):
    """`ctrlbox run -c dt --target hw`: one line, exit 2, before the port is even opened."""
    from typer.testing import CliRunner

    from ctrlbox.cli import app
    from ctrlbox.learned.controller import LearnedController

    slow = np.full(30, 9000.0)
    monkeypatch.setattr(LearnedController, "_time_steps", lambda self, x, n: (slow, slow))
    r = CliRunner().invoke(app, ["run", "-c", "dt", "--task", "stabilize", "--target", "hw",
                                 "--port", "/nonexistent/port"])  # fmt: skip
    assert r.exit_code == 2, r.output
    errors = [x for x in r.stderr.splitlines() if x.startswith("error:")]
    assert len(errors) == 1 and "it would fall behind the rig; try -o runtime=onnx" in errors[0]
    assert "cannot open" not in r.stderr
