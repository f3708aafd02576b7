"""The whole hardware path against the device emulator over a pseudo-terminal."""

from __future__ import annotations

import json
import signal
import subprocess
import time

import pytest
from clitools import ctrlbox_command, env_wide
from hwtools import EMULATOR_STALE, REALTIME

SIM_TOLERANCE = 0.05  # return difference hw vs sim --sensor-model (same controller, same task)


def run_cli(*args: str, timeout: float = 60) -> tuple[subprocess.CompletedProcess, dict | None]:
    p = subprocess.run(
        ctrlbox_command("run", *args, "--json"),
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env_wide(),
    )
    lines = p.stdout.strip().splitlines()
    return p, (json.loads(lines[-1]) if lines else None)


def stabilize_args(
    emulator, *extra: str, stale: tuple[str, ...] = EMULATOR_STALE, controller: str = "lqr"
) -> list[str]:
    """`ctrlbox run` arguments: LQR (or ``controller``) on stabilize through the emulator (started
    upright, so the device's zero is used), with the stale limit of a shared CPU unless
    ``stale=()``."""
    return [
        "-c",
        controller,
        "--task",
        "stabilize",
        "--target",
        "hw",
        "--port",
        str(emulator.link_path),
        "--target-option",
        "zero=device",
        *stale,
        *extra,
    ]


def stabilize_through(emulator, seconds: float) -> tuple[subprocess.CompletedProcess, dict | None]:
    return run_cli(*stabilize_args(emulator, "--duration", str(seconds)))


def sim_return(*args: str) -> float:
    p, summary = run_cli(*args, "--target", "sim", "--sensor-model", "--episodes", "10")
    assert p.returncode == 0, p.stderr
    return summary["return_mean"]


@REALTIME
@pytest.mark.emulator_args("--initial", "upright")
def test_lqr_holds_upright_through_the_emulator_as_in_simulation(emulator, tmp_path):
    tlog = tmp_path / "run.tlog"
    p, s = run_cli(*stabilize_args(emulator, "--target-option", f"tlog={tlog}"))
    assert p.returncode == 0, p.stderr
    assert s["steps"] == [1500] and not any(s["terminated"])
    assert s["returns"][0] == pytest.approx(
        sim_return("-c", "lqr", "--task", "stabilize"), abs=SIM_TOLERANCE
    )
    stats = s["target_stats"]
    assert stats["missed_states"] == 0 and stats["crc_errors"] == 0
    assert stats["commands"] >= 1500
    # Every command of the run reached the device, the last one a zero with the motor disabled.
    commands = [e for e in emulator.events() if e[1] in ("command", "disable")]
    assert len(commands) >= 1500
    assert commands[-1][3] == 0.0 and commands[-1][4] == 0


@REALTIME
def test_energy_swingup_with_lqr_handover_through_the_emulator(emulator):
    p, s = run_cli(
        "-c",
        "energy",
        "--handover",
        "lqr",
        "--task",
        "swingup",
        "--target",
        "hw",
        "--port",
        str(emulator.link_path),
        *EMULATOR_STALE,
    )
    assert p.returncode == 0, p.stderr
    assert not any(s["terminated"]) and len(s["switch_steps"][0]) == 1
    sim = sim_return("-c", "energy", "--handover", "lqr", "--task", "swingup")
    # The rig starts exactly at rest (the sim's start is jittered), so allow twice the tolerance.
    assert s["returns"][0] == pytest.approx(sim, abs=2 * SIM_TOLERANCE)


@REALTIME
@pytest.mark.parametrize("mode", ["streaming=false", "streaming=true"])
@pytest.mark.emulator_args("--initial", "upright")
def test_a_learned_policy_loses_no_state_at_the_start_of_its_episode(emulator, mode):
    """The shipped DLSTM, window and streaming, from a cold process: the episode starts on a
    fresh state. The filter's first construction (filterpy and SciPy imported, 0.6 s) used to fall
    between the first state and the loop's first step; the states the device dropped meanwhile
    showed as some 130 lost at the start of every episode of the rig table. (The LQR runs above
    never saw it: python-control imports SciPy before the target starts.)"""
    p, s = run_cli(*stabilize_args(emulator, "--duration", "2", "-o", mode, controller="dlstm"))
    if p.returncode == 2 and "would fall behind the rig" in p.stderr:
        # the window step's warm-up p99 was over the 4 ms period (a loaded machine), so the run
        # was refused before it started, as it must be: what this test checks cannot be seen
        pytest.skip(f"this machine is too busy for the window step now: {p.stderr.strip()}")
    assert p.returncode == 0, p.stderr
    assert s["steps"] == [500] and not any(s["terminated"])
    assert s["target_stats"]["missed_states"] == 0


@REALTIME
@pytest.mark.emulator_args("--initial", "upright")
def test_consecutive_runs_against_one_emulator_each_start_upright(emulator):
    """README starts one emulator and runs several examples against it. Each run is a new host
    connection, which the emulator starts from --initial: the second run holds as the first
    (it used to start from the pendulum the first run left to fall, and stopped at the arm
    limit after 0.4 s)."""
    for _ in range(2):
        p, s = stabilize_through(emulator, seconds=2)
        assert p.returncode == 0, p.stderr
        assert s["steps"] == [500] and not any(s["terminated"])
        assert s["return_mean"] > 0.98 * 2.0
    err = emulator.finish()
    assert err.count("new host connection: state reset to upright") == 2, err


@REALTIME
@pytest.mark.emulator_args("--initial", "upright", "--drop", "0.1")
def test_dropped_states_are_bridged_and_counted(emulator):
    p, s = stabilize_through(emulator, seconds=3)
    assert p.returncode == 0, p.stderr
    stats = s["target_stats"]
    # About 10 % of 750 states are lost: binomial, ± 5 standard deviations.
    assert 75 - 5 * 8.2 < stats["missed_states"] < 75 + 5 * 8.2
    assert s["steps"] == [750] and s["return_mean"] > 0.98 * 3.0


@REALTIME
@pytest.mark.emulator_args("--initial", "upright", "--corrupt", "0.05")
def test_corrupted_bytes_are_counted_not_fatal(emulator):
    p, s = stabilize_through(emulator, seconds=3)
    assert p.returncode == 0, p.stderr
    assert s["target_stats"]["crc_errors"] > 10
    assert s["steps"] == [750] and not any(s["terminated"])


def _ignore_sigint() -> None:
    # As a process started in the background of a non-interactive shell inherits it: SIGINT
    # ignored, so Python installs no Ctrl-C handler of its own. ``ctrlbox run`` installs one.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def start_host(emulator, *args):
    return subprocess.Popen(
        ctrlbox_command("run", *stabilize_args(emulator, *args)),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env_wide(),
        preexec_fn=_ignore_sigint,
    )


def wait_for_commands(emulator, n=100, timeout=15.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if emulator.log_path.exists() and len(emulator.events()) >= n:
            return
        time.sleep(0.05)
    raise AssertionError("the host never started commanding")


@REALTIME
@pytest.mark.emulator_args("--initial", "upright")
def test_killing_the_emulator_stops_the_host_with_a_clear_message(emulator):
    host = start_host(emulator)
    wait_for_commands(emulator)
    killed = time.monotonic()
    emulator.proc.kill()
    _out, err = host.communicate(timeout=10)
    stopped = time.monotonic() - killed
    assert host.returncode == 1
    assert "link lost" in err or "no state" in err
    assert stopped < 3.0  # a few periods of detection plus the interpreter's exit


@REALTIME
@pytest.mark.emulator_args("--initial", "upright", "--watchdog-ms", "50")
def test_sigkill_of_the_host_trips_the_device_watchdog(emulator):
    host = start_host(emulator)
    wait_for_commands(emulator)
    host.kill()
    host.wait()
    time.sleep(0.3)
    events = emulator.events()
    last_command = max(e[0] for e in events if e[1] == "command")
    watchdog = [e for e in events if e[1] == "watchdog" and e[0] > last_command]
    assert watchdog, "the watchdog never zeroed the motor"
    assert watchdog[0][0] - last_command <= 0.050 + 0.008  # its period plus two ticks


@REALTIME
@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
@pytest.mark.emulator_args("--initial", "upright")
def test_ctrl_c_and_sigterm_put_a_zero_command_on_the_wire(emulator, sig, code):
    host = start_host(emulator, "--duration", "30")
    wait_for_commands(emulator)
    host.send_signal(sig)
    out, err = host.communicate(timeout=10)
    assert host.returncode == code, err
    time.sleep(0.1)
    received = [e for e in emulator.events() if e[1] in ("command", "disable")]
    assert received[-1][3] == 0.0 and received[-1][4] == 0
    assert "return (mean ± std)" in out  # the summary of what ran is still printed


@REALTIME
def test_leaving_the_arm_limit_stops_the_run(emulator):
    # The energy swing-up swings the arm by about ±0.5 rad: a 0.2 rad limit must stop it.
    p, s = run_cli(
        "-c",
        "energy",
        "--task",
        "swingup",
        "--target",
        "hw",
        "--port",
        str(emulator.link_path),
        "--target-option",
        "arm_limit=0.2",
        *EMULATOR_STALE,
    )
    assert p.returncode == 1
    assert "beyond the limit" in p.stderr
    assert s["terminated"] == [True] and s["steps"][0] < 1500
    received = [e for e in emulator.events() if e[1] in ("command", "disable")]
    assert received[-1][3] == 0.0 and received[-1][4] == 0


@REALTIME
@pytest.mark.emulator_args("--initial", "hanging", "--alpha-offset", "0.3")
def test_the_recorded_states_are_the_device_samples_in_order(emulator, tmp_path):
    """The energy swing-up of a pendulum already swinging (0.3 rad): the recorded ``/state`` row
    by row is the device's samples as the ``.tlog`` holds them, each step's row the sample its
    command led to. It used to record the state before the command (the hw target's state changed
    only on a read), so the first two rows were one and every row trailed the log by a sample."""
    import math

    import numpy as np

    from ctrlbox.hw.tlog import read_tlog
    from ctrlbox.recording import read_scalars

    tlog, rrd = tmp_path / "run.tlog", tmp_path / "run.rrd"
    p, s = run_cli(
        "-c", "energy", "--task", "swingup", "--duration", "1", "--target", "hw",
        "--port", str(emulator.link_path), "--target-option", "zero=device",
        "--target-option", f"tlog={tlog}", "--record", str(rrd), *EMULATOR_STALE,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    names = ("theta", "alpha", "theta_dot", "alpha_dot")
    recorded = np.column_stack([read_scalars(rrd, f"/state/{n}")[1] for n in names])
    assert len(recorded) == s["steps"][0]  # the state before each step
    data = read_tlog(tlog)
    logged = np.column_stack([data.theta_counts, data.alpha_counts]) * (2 * math.pi / 2048)
    # The episode's first state is the last sample before the first command (zero=device: the
    # log's angles are the run's); each later row is a later sample, in order, and the next one
    # unless the host fell behind and skipped samples (late_states).
    first = int(np.searchsorted(data.state_record, data.command_record[0])) - 1
    rows, k = [], first
    for angles in recorded[:, :2]:
        while k < len(logged) and not np.allclose(logged[k], angles, atol=1e-9):
            k += 1
        assert k < len(logged), f"row {len(rows)} {angles} is no later sample of the log"
        rows.append(k)
        k += 1
    assert rows[0] == first
    if not np.allclose(logged[first], logged[first + 1]):  # the device's first two samples differ
        assert not np.array_equal(recorded[0], recorded[1])  # and so do the run's first two rows
    stats = s["target_stats"]
    if not stats["late_states"] and not stats["missed_states"]:
        assert rows == list(range(first, first + len(recorded)))


def test_no_device_on_the_port_is_a_clear_error(tmp_path):
    p, _ = run_cli("-c", "lqr", "--target", "hw", "--port", str(tmp_path / "nothing"))
    assert p.returncode == 1
    assert "cannot open" in p.stderr


@pytest.mark.slow
@pytest.mark.parametrize("drop", ["0", "0.05"])
def test_a_minute_of_lqr_at_250_hz(tmp_path, drop):
    from hwtools import Rig

    rig = Rig(tmp_path, "--initial", "upright", "--drop", drop)
    try:
        # The default stale limit: this is the real-time check, on a quiet machine (slow suite).
        p, s = run_cli(*stabilize_args(rig, "--duration", "60", stale=()), timeout=120)
    finally:
        rig.stop()
    assert p.returncode == 0, p.stderr
    assert s["steps"] == [15000] and not any(s["terminated"])
    assert s["deadline_misses"] <= 15  # 0.1 %
    stats = s["target_stats"]
    if drop == "0":
        assert stats["missed_states"] == 0 and stats["crc_errors"] == 0
    assert s["return_mean"] > 0.99 * 60.0


@pytest.mark.emulator_args("--initial", "upright", "--counts-per-rev", "8192")
def test_the_state_filter_takes_the_encoder_resolution_the_device_reports(emulator):
    """A rig with 8192-count encoders: its FURUTA_CONFIG sets the Kalman filter's measurement
    noise (the quantization of one count), not the default rig's 2048 counts."""
    import math

    import numpy as np

    from ctrlbox.hw.target import HwTarget
    from ctrlbox.model import FurutaModel
    from ctrlbox.targets.base import TargetConfig

    options = {"zero": "device", "tlog": "none"}
    target = HwTarget(
        FurutaModel(), 1 / 250, TargetConfig(options={"port": str(emulator.link_path), **options})
    )
    try:
        x = target.reset(np.zeros((1, 4)))
        assert target.counts_per_rev == 8192
        assert target._estimator.angle_std == pytest.approx(2 * math.pi / 8192 / math.sqrt(12))
        assert (
            abs(abs(float(np.asarray(x).reshape(-1)[1])) - math.pi) < 1e-3
        )  # upright, read at 8192
    finally:
        target.close()


def test_a_device_of_another_protocol_version_is_refused_in_one_line(emulator, monkeypatch):
    """A host that expects version 2 meets a device (the emulator) of version 1."""
    import ctrlbox.hw.target as hw_target
    from ctrlbox.model import FurutaModel
    from ctrlbox.targets.base import TargetConfig

    monkeypatch.setattr(hw_target, "PROTOCOL_VERSION", 2)
    options = {"zero": "device", "tlog": "none"}
    config = TargetConfig(options={"port": str(emulator.link_path), **options})
    with pytest.raises(hw_target.TargetError) as refused:
        hw_target.HwTarget(FurutaModel(), 1 / 250, config).close()
    message = str(refused.value)
    assert "version 1" in message and "version 2" in message and "\n" not in message
    assert "firmware" in message


@pytest.mark.emulator_args("--initial", "upright")
def test_the_termination_box_is_checked_once_a_step(emulator, monkeypatch):
    """The task's box is the loop's termination test; the hw target checked it again on every
    state it filtered (and stopped the whole run where the loop would end the episode)."""
    import dataclasses

    import numpy as np

    import ctrlbox.hw.target as hw_target
    import ctrlbox.loop as loop
    from ctrlbox.model import FurutaModel
    from ctrlbox.targets.base import TargetConfig
    from ctrlbox.tasks import get_task
    from ctrlbox.tasks.furuta import out_of_bounds

    calls = []

    def counted(x):
        calls.append(1)
        return out_of_bounds(x)

    # The task's own test (what the loop calls), and the hw target's copy where it has one.
    task = dataclasses.replace(get_task("stabilize"), terminated=counted)
    monkeypatch.setattr(hw_target, "out_of_bounds", counted, raising=False)

    class Zero:
        def reset(self, n):
            pass

        def __call__(self, x, r):
            return np.zeros(len(x))

    options = {"zero": "device", "tlog": "none"}
    target = hw_target.HwTarget(
        FurutaModel(), 1 / 250, TargetConfig(options={"port": str(emulator.link_path), **options})
    )
    try:
        result = loop.run(target, Zero(), task, loop.LoopConfig(horizon=50))
    finally:
        target.close()
    assert result.stop_reason is None and len(result.episodes[0].rewards) == 50
    assert len(calls) == 50
