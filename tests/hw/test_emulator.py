"""The device emulator (`ctrlbox emulate`) in a subprocess, driven by a host written here.

The emulator runs in real time; each test starts its own, so a test's physics and faults do not
depend on another's. Timing bounds are loose enough for a loaded 2-core machine but tight enough
to catch a missing feature (a delay that is not applied, a watchdog that never trips).
"""

from __future__ import annotations

import math
import os
import select
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from clitools import ctrlbox_command
from hwtools import MAV, REALTIME, Rig

from ctrlbox import FurutaModel
from ctrlbox.hw.link import DEVICE_SYSTEM_ID, FrameParser, Link

CPR = 2048
PERIOD_S = 1 / 250


class Host:
    """The host side: a Link on the emulator's port, collecting messages with arrival times."""

    def __init__(self, path: Path) -> None:
        self.link = Link.open(str(path))
        self.m = self.link.module
        self.seq = 0
        self.sent: dict[int, float] = {}  # command seq -> host send time

    def heartbeat(self) -> None:
        self.link.send(self.m.MAVLink_heartbeat_message(0, 8, 0, 0, 4, 3))

    def command(self, voltage: float, enable: int = 1) -> int:
        self.seq += 1
        self.link.send(self.m.MAVLink_furuta_command_message(self.seq, voltage, enable))
        self.sent[self.seq] = time.monotonic()
        return self.seq

    def collect(self, seconds: float, respond=None, until=None) -> list[tuple[float, object]]:
        """``(arrival time, message)`` for ``seconds``; ``respond(state)`` after each state."""
        out: list[tuple[float, object]] = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            for msg in self.link.poll(0.01):
                out.append((time.monotonic(), msg))
                if respond is not None and msg.get_type() == "FURUTA_STATE":
                    respond(msg)
                if until is not None and until(msg):
                    return out
        return out

    def handshake(self) -> object:
        self.heartbeat()
        got = self.collect(2.0, until=lambda msg: msg.get_type() == "FURUTA_CONFIG")
        configs = [msg for _, msg in got if msg.get_type() == "FURUTA_CONFIG"]
        assert configs, "no FURUTA_CONFIG within 2 s of a host heartbeat"
        return configs[0]

    def close(self) -> None:
        self.link.close()


def states(messages) -> list:
    return [msg for _, msg in messages if msg.get_type() == "FURUTA_STATE"]


@pytest.fixture
def rigs(tmp_path):
    started: list[Rig] = []

    def start(*args: str) -> Rig:
        started.append(Rig(tmp_path, *args))
        return started[-1]

    yield start
    for rig in started:
        if rig.proc.poll() is None:
            rig.proc.kill()
            rig.proc.communicate()


@REALTIME
def test_handshake_answers_until_the_host_commands(rigs):
    rig = rigs("--watchdog-ms", "80", "--rate", "250")
    host = Host(rig.link_path)
    host.heartbeat()
    got = host.collect(1.0, until=lambda msg: msg.get_type() == "FURUTA_CONFIG")
    kinds = [msg.get_type() for _, msg in got]
    assert "FURUTA_CONFIG" in kinds and "HEARTBEAT" in kinds[: kinds.index("FURUTA_CONFIG")]
    config = next(msg for _, msg in got if msg.get_type() == "FURUTA_CONFIG")
    assert config.get_srcSystem() == DEVICE_SYSTEM_ID
    assert (config.protocol_version, config.counts_per_rev) == (1, CPR)
    assert (config.rate_hz, config.watchdog_ms, config.voltage_limit) == (250, 80, 5.0)
    # While the host commands, a heartbeat gets no FURUTA_CONFIG.
    host.command(0.0)
    host.collect(0.1, respond=lambda s: host.command(0.0))
    host.heartbeat()
    later = host.collect(0.3, respond=lambda s: host.command(0.0))
    assert "FURUTA_CONFIG" not in [msg.get_type() for _, msg in later]
    host.close()
    assert "missed ticks" in rig.finish()


@REALTIME
def test_state_rate_and_contiguous_seq(rigs):
    rig = rigs()
    host = Host(rig.link_path)
    got = [(t, m) for t, m in host.collect(2.0) if m.get_type() == "FURUTA_STATE"]
    rate = (len(got) - 1) / (got[-1][0] - got[0][0])
    assert abs(rate - 250) < 0.03 * 250, rate
    seqs = np.array([m.seq for _, m in got])
    assert (np.diff(seqs) == 1).all(), "seq gaps without fault injection"
    assert (np.diff([m.time_us for _, m in got]) == 4000).all()
    assert host.link.stats.crc_errors == 0
    host.close()
    rig.finish()


@REALTIME
def test_hanging_rest_then_open_loop_matches_the_model(rigs):
    rig = rigs("--watchdog-ms", "500")  # a slow host must not trip it: this test is physics
    host = Host(rig.link_path)
    host.handshake()
    rest = states(host.collect(0.3))
    assert rest and all((s.theta_counts, s.alpha_counts, s.voltage) == (0, 0, 0.0) for s in rest)
    host.command(1.0)
    run = states(host.collect(0.6, respond=lambda s: host.command(1.0)))
    k0 = next(i for i, s in enumerate(run) if s.voltage == 1.0)
    applied = run[k0:]
    assert all(s.voltage == 1.0 for s in applied)
    assert (np.diff([s.seq for s in applied]) == 1).all()
    assert len(applied) >= 100
    # The command applies from the tick at which it arrived (the device logged that tick).
    first_cmd = next(row for row in rig.log() if row["event"] == "command")
    assert float(first_cmd["device_time_s"]) == pytest.approx(applied[0].time_us / 1e6, abs=1e-6)
    model, x = FurutaModel(), np.zeros(4)  # at rest, hanging, when 1 V starts
    worst = 0
    for s in applied:
        counts = np.round(x[:2] * CPR / (2 * math.pi))
        worst = max(worst, abs(counts[0] - s.theta_counts), abs(counts[1] - s.alpha_counts))
        x = model.step(x, 1.0, PERIOD_S)
    assert worst <= 2, f"emulator and FurutaModel differ by {worst} counts"
    assert applied[-1].theta_counts > 200  # +1 V turns the arm the positive way
    assert np.all(np.diff([s.theta_counts for s in applied]) >= 0)
    host.close()
    rig.finish()


@REALTIME
def test_upright_start(rigs):
    rig = rigs("--initial", "upright")
    host = Host(rig.link_path)
    got = states(host.collect(0.3))
    assert got and all(abs(s.alpha_counts - CPR // 2) <= 1 and s.theta_counts == 0 for s in got)
    host.close()
    rig.finish()


@REALTIME
def test_watchdog_bad_command_and_disable(rigs):
    rig = rigs("--watchdog-ms", "50")
    m = (host := Host(rig.link_path)).m
    host.handshake()
    host.collect(0.3, respond=lambda s: host.command(0.5))
    last_sent = host.sent[host.seq]
    after = host.collect(0.4)
    tripped = [(t, s) for t, s in after if s.get_type() == "FURUTA_STATE" and s.status & 2]
    assert tripped, "no state with WATCHDOG_TRIPPED after commands stopped"
    assert tripped[0][0] - last_sent < 0.050 + 0.040
    assert all(s.voltage == 0.0 and not s.status & 1 for _, s in tripped)
    faults = [s for _, s in after if s.get_type() == "FURUTA_FAULT"]
    assert faults and {f.code for f in faults} == {m.FURUTA_FAULT_WATCHDOG}
    rows = rig.log()
    i = next(i for i, row in enumerate(rows) if row["event"] == "watchdog")
    assert rows[i - 1]["event"] == "command" and int(rows[i - 1]["seq"]) == host.seq
    silence = float(rows[i]["device_time_s"]) - float(rows[i - 1]["device_time_s"])
    assert 0.050 <= silence <= 0.050 + 2 * PERIOD_S + 1e-6
    # The next enable=1 command clears the trip; a NaN is refused; enable=0 disables.
    host.command(0.5)
    on = states(host.collect(0.1, respond=lambda s: host.command(0.5)))
    assert on[-1].voltage == 0.5 and on[-1].status & 3 == 1
    host.command(float("nan"))
    bad = host.collect(0.05, respond=lambda s: None)
    assert m.FURUTA_FAULT_BAD_COMMAND in [s.code for _, s in bad if s.get_type() == "FURUTA_FAULT"]
    assert states(bad)[-1].voltage == 0.0 and states(bad)[-1].status & 8
    host.command(0.0, enable=0)
    host.collect(0.02)
    events = [row["event"] for row in rig.log()]
    assert events[-3:] == ["command", "fault", "disable"]
    assert rig.log()[-2]["voltage"] == "nan"
    host.close()
    rig.finish()


@REALTIME
def test_drop_makes_binomial_seq_gaps(rigs):
    rig = rigs("--drop", "0.1", "--seed", "3")
    host = Host(rig.link_path)
    seqs = np.array([s.seq for s in states(host.collect(2.0))])
    n = seqs[-1] - seqs[0]
    missing = n - (len(seqs) - 1)
    sd = math.sqrt(n * 0.1 * 0.9)
    assert abs(missing - 0.1 * n) < 5 * sd, (missing, n)
    assert host.link.stats.crc_errors == 0
    host.close()
    rig.finish()


@REALTIME
def test_corrupt_bytes_are_caught_by_the_crc(rigs):
    rig = rigs("--corrupt", "0.1", "--seed", "4")
    host = Host(rig.link_path)
    got = states(host.collect(2.0))
    n = got[-1].seq - got[0].seq + 1
    assert host.link.stats.crc_errors >= 0.03 * n
    assert len(got) >= 0.75 * n
    host.close()
    rig.finish()


@REALTIME
def test_delay_shifts_states_by_the_delay(rigs):
    rig = rigs("--delay-ms", "20")
    host = Host(rig.link_path)
    trigger: dict[int, int] = {}  # command seq -> time_us of the state it answered

    def answer(state) -> None:
        trigger[host.command(0.0, enable=0)] = state.time_us

    host.collect(1.0, respond=answer)
    arrivals = {int(r["seq"]): float(r["device_time_s"]) for r in rig.log()}
    # Host receive time in device time: the device sees the answer one tick after it was sent.
    shift = np.median([arrivals[q] - trigger[q] / 1e6 for q in trigger if q in arrivals])
    assert 0.020 <= shift <= 0.020 + PERIOD_S + 0.0015, shift
    host.close()
    rig.finish()


@REALTIME
def test_disconnect_after(rigs):
    rig = rigs("--disconnect-after", "1")
    host = Host(rig.link_path)
    with pytest.raises(ConnectionError):
        while time.monotonic() - rig.started < 5:
            host.link.poll(0.05)
    elapsed = time.monotonic() - rig.started
    assert 0.8 < elapsed < 1.6, elapsed
    assert rig.proc.wait(timeout=5) == 0
    assert not rig.link_path.is_symlink()
    host.close()


@REALTIME
def test_host_closes_and_reopens(rigs):
    rig = rigs()
    host = Host(rig.link_path)
    host.handshake()
    host.collect(0.2, respond=lambda s: host.command(0.3))
    last = states(host.collect(0.05))[-1]
    host.close()  # without disabling: the watchdog stops the motor
    closed_at = time.monotonic()
    time.sleep(0.5)
    host = Host(rig.link_path)
    host.handshake()  # a new session gets the handshake again
    fresh = states(host.collect(0.1))
    gap = fresh[0].time_us - last.time_us
    assert gap >= 1e6 * (time.monotonic() - closed_at - 0.2), "stale states after reopening"
    # The watchdog zeroed the motor; the new handshake cleared the trip (it was the old host's),
    # and the motor stays off until this host commands.
    assert fresh[0].voltage == 0.0 and fresh[0].status & (MAV.FURUTA_STATUS_MOTOR_ENABLED) == 0
    assert fresh[0].status & (MAV.FURUTA_STATUS_WATCHDOG_TRIPPED | MAV.FURUTA_STATUS_FAULT) == 0
    assert [e for e in rig.events() if e[1] == "watchdog"], "the watchdog never tripped"
    host.close()
    # A host that opens without flushing (not pyserial) reads at most ~0.25 s of old states.
    time.sleep(0.6)
    fd = os.open(rig.link_path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    parser, backlog, end = FrameParser(), [], time.monotonic() + 0.1
    try:
        while time.monotonic() < end:  # what was queued (4 KiB per read at most), then 0.1 s more
            if select.select([fd], [], [], 0.01)[0]:
                backlog += states((0.0, m) for m in parser.feed(os.read(fd, 4096)))
    finally:
        os.close(fd)
    assert backlog and (backlog[-1].time_us - backlog[0].time_us) <= 450_000
    assert rig.proc.poll() is None
    rig.finish()


def _push_then_reconnect(rig: Rig) -> tuple[object, list]:
    """A host swings the arm with 2 V for 0.3 s, disables and leaves; a second host connects,
    its handshake's heartbeat sent three times (as a host retries). The first host's last state,
    and the second's states after its FURUTA_CONFIG."""
    host = Host(rig.link_path)
    host.handshake()
    moved = states(host.collect(0.3, respond=lambda s: host.command(2.0)))[-1]
    host.command(0.0, enable=0)
    host.close()
    time.sleep(0.5)  # past the watchdog period: a host no longer commands (Emulator._commanded)
    host = Host(rig.link_path)
    for _ in range(3):
        host.heartbeat()
        time.sleep(0.05)
    got = host.collect(2.0)
    kinds = [msg.get_type() for _, msg in got]
    assert "FURUTA_CONFIG" in kinds
    after = states(got[kinds.index("FURUTA_CONFIG") :])
    host.close()
    return moved, after


@REALTIME
def test_a_new_host_connection_starts_from_the_initial_state(rigs):
    """Each run is a fresh episode, as an operator resets a rig: the pendulum and arm the last
    host moved are back at rest where --initial puts them, and the emulator says so once per
    connection (a handshake's repeated heartbeats are one)."""
    rig = rigs()
    moved, after = _push_then_reconnect(rig)
    assert abs(moved.theta_counts) > 50  # the first host did move the arm
    assert after and all((s.theta_counts, s.alpha_counts, s.voltage) == (0, 0, 0.0) for s in after)
    assert all(s.status & MAV.FURUTA_STATUS_MOTOR_ENABLED == 0 for s in after)
    err = rig.finish()
    assert err.count("new host connection: state reset to hanging") == 2, err


@REALTIME
def test_keep_state_leaves_the_pendulum_where_the_last_host_left_it(rigs):
    rig = rigs("--keep-state")
    moved, after = _push_then_reconnect(rig)
    assert abs(moved.theta_counts) > 50
    assert after and abs(after[0].theta_counts) > 50  # still out there, coasting
    err = rig.finish()
    assert err.count("new host connection: state kept (--keep-state)") == 2, err
    assert "state reset" not in err


def test_bad_options_exit_2(tmp_path):
    regular = tmp_path / "not-a-link"
    regular.write_text("keep me")
    cases = {
        "--drop": ["--drop", "1.5"],
        "--corrupt": ["--corrupt", "-0.1"],
        "--rate": ["--rate", "0"],
        "--initial": ["--initial", "sideways"],
        "--watchdog-ms": ["--watchdog-ms", "0"],
        "--delay-ms": ["--delay-ms", "-1"],
        "--disconnect-after": ["--disconnect-after", "0"],
        "--counts-per-rev": ["--counts-per-rev", "0"],
        "not a symlink": ["--link", str(regular)],
    }
    base = ctrlbox_command("emulate")
    pipes = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True}
    procs = {key: subprocess.Popen(base + args, **pipes) for key, args in cases.items()}
    for key, proc in procs.items():
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 2, (key, out, err)
        assert key in " ".join(err.split()), (key, err)  # rich wraps long lines
        assert "listening" not in out
    assert regular.read_text() == "keep me"


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signals_exit_cleanly(rigs, sig):
    rig = rigs()
    time.sleep(0.3)
    err = rig.finish(sig)
    assert "ticks" in err
