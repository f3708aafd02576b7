"""Reading a .tlog back: the arrays a Link wrote, their episode, damaged files, the replay."""

from __future__ import annotations

import math
import os
import socket
from pathlib import Path

import numpy as np
import pytest

from ctrlbox import recording
from ctrlbox.hw import dialect, tlog
from ctrlbox.hw.link import DEVICE_SYSTEM_ID, FdStream, Link
from ctrlbox.hw.tlog import read_tlog, round_trip_us, tlog_to_episode
from ctrlbox.tasks.furuta import reward

MAV = dialect.load()
RECEIVED = [*range(0, 10), *range(13, 30)]  # state seq 10, 11, 12 lost on the wire
STEP = 2 * math.pi / 2048


def theta_counts(seq: int) -> int:
    return 5 * seq  # a steady turn of the arm: 5 counts per 4 ms sample, 3.83 rad/s


def alpha_counts(seq: int) -> int:
    return -2 * seq + 1


def poll_until(link: Link, count: int) -> list:
    got: list = []
    for _ in range(100):
        if len(got) >= count:
            break
        got += link.poll(0.05)
    assert len(got) == count
    return got


def record_session(path: Path, received=RECEIVED, fault: bool = False) -> list[tuple]:
    """A host Link logging to ``path`` that answers every state; returns the commands sent.

    The device side sends its configuration, the states of ``received``, and a fault if asked.
    """
    host_end, device_end = socket.socketpair()
    device = Link(FdStream(os.dup(device_end.fileno())), system_id=DEVICE_SYSTEM_ID)
    host = Link(FdStream(os.dup(host_end.fileno())), tlog=path)
    host_end.close()
    device_end.close()
    sent = []
    try:
        device.send(MAV.MAVLink_furuta_config_message(1, 2048, 250, 50, 5.0))
        poll_until(host, 1)
        for n, seq in enumerate(received):
            state = MAV.MAVLink_furuta_state_message(
                1000 + 4000 * seq, seq, theta_counts(seq), alpha_counts(seq), n, 0.125 * n, 1
            )
            device.send(state)
            poll_until(host, 1)
            command = (n + 1, float(np.float32(0.25 * (n + 1) - 3)), int(seq != 29))
            host.send(MAV.MAVLink_furuta_command_message(*command))
            sent.append(command)
            poll_until(device, 1)
        if fault:
            device.send(MAV.MAVLink_furuta_fault_message(999_000, 2, b"arm limit"))
            poll_until(host, 1)
    finally:
        host.close()
        device.close()
    return sent


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> tuple[Path, list[tuple]]:
    path = tmp_path_factory.mktemp("tlog") / "run.tlog"
    return path, record_session(path)


# --------------------------------------------------------------------- read_tlog
def test_read_tlog_gives_back_what_the_link_logged(session) -> None:
    path, sent = session
    data = read_tlog(path)
    assert list(data.state_seq) == RECEIVED
    assert list(data.theta_counts) == [theta_counts(s) for s in RECEIVED]
    assert list(data.alpha_counts) == [alpha_counts(s) for s in RECEIVED]
    assert list(data.state_time_us) == [1000 + 4000 * s for s in RECEIVED]
    assert list(data.state_command_seq) == list(range(len(RECEIVED)))
    assert np.array_equal(data.state_voltage, 0.125 * np.arange(len(RECEIVED)))
    commands = zip(data.command_seq, data.command_voltage, data.command_enable, strict=True)
    assert list(commands) == sent
    assert data.config == {
        "protocol_version": 1,
        "counts_per_rev": 2048,
        "rate_hz": 250,
        "watchdog_ms": 50,
        "voltage_limit": 5.0,
    }
    # Record 0 is the config; then each state is followed by the command that answers it.
    assert list(data.state_record) == list(range(1, 2 * len(RECEIVED), 2))
    assert list(data.command_record) == list(range(2, 2 * len(RECEIVED) + 1, 2))
    assert data.records == 1 + 2 * len(RECEIVED)
    assert not data.truncated and data.bad_records == 0
    host = np.concatenate([data.state_host_us, data.command_host_us])
    assert np.all(np.diff(np.sort(host)) >= 0)
    assert abs(host.min() / 1e6 - os.path.getmtime(path)) < 60  # µs since the epoch
    rtt = round_trip_us(data)  # command k is echoed by the next state
    assert len(rtt) == len(RECEIVED) - 1 and np.all(rtt >= 0)
    assert data.fault_text == [] and len(data.fault_code) == 0


def test_read_tlog_leaves_pymavlink_as_it_found_it(session) -> None:
    from pymavlink import mavutil

    def pymavlink_state() -> tuple:
        env = os.environ.get("MAVLINK20")
        return mavutil.mavlink, mavutil.current_dialect, mavutil.mavfile_global, env

    before = pymavlink_state()
    read_tlog(session[0])
    assert pymavlink_state() == before


def test_faults_are_read_and_end_the_episode(tmp_path) -> None:
    path = tmp_path / "fault.tlog"
    record_session(path, received=[0, 1, 2], fault=True)
    data = read_tlog(path)
    assert list(data.fault_code) == [2] and data.fault_text == ["arm limit"]
    assert list(data.fault_time_us) == [999_000]
    assert tlog_to_episode(data).terminated


# --------------------------------------------------------------------- tlog_to_episode
def test_episode_angles_are_the_counts_in_rad_and_the_gap_is_bridged(session) -> None:
    data = read_tlog(session[0])
    episode = tlog_to_episode(data)
    assert episode.steps == 29 and episode.states.shape == (30, 4) and episode.dt == 0.004
    rows = np.array(RECEIVED)
    assert np.array_equal(episode.states[rows, 0], data.theta_counts * STEP)
    assert np.array_equal(episode.states[rows, 1], data.alpha_counts * STEP)
    # Rows 10-12 were lost: the filter predicts them, close to the ramp the counts follow.
    lost = np.array([10, 11, 12])
    ramp = np.column_stack([[theta_counts(s) for s in lost], [alpha_counts(s) for s in lost]])
    assert np.all(np.abs(episode.states[lost, :2] - ramp * STEP) < 3 * STEP)
    assert np.all(np.isfinite(episode.states)) and np.all(np.isfinite(episode.estimates))
    # The rates converge to the ramp's: 5 and -2 counts per 4 ms.
    assert episode.states[-1, 2] == pytest.approx(5 * STEP / 0.004, rel=0.02)
    assert episode.states[-1, 3] == pytest.approx(-2 * STEP / 0.004, rel=0.02)
    assert np.array_equal(episode.estimates, tlog_to_episode(data).estimates)  # deterministic


def test_episode_actions_applied_and_rewards(session) -> None:
    data = read_tlog(session[0])
    episode = tlog_to_episode(data)
    volts = np.where(data.command_enable != 0, data.command_voltage, 0.0)
    by_row = dict(zip(RECEIVED, volts, strict=True))
    for row in range(episode.steps):
        # a lost sample got no answer: the device held the command before it
        expected = by_row.get(row, by_row[9])
        assert episode.actions[row] == expected, row
    device = dict(zip(RECEIVED, data.state_voltage, strict=True))
    for row in range(episode.steps):  # what the device reports at the next sample
        assert episode.applied[row] == device.get(row + 1, device[9]), row
    assert np.array_equal(episode.rewards, reward(episode.states[:-1], episode.actions, 0.004))
    assert np.array_equal(episode.modes, np.zeros(29)) and len(episode.latency_us) == 0
    assert not episode.terminated


def test_episode_counts_per_rev_and_dt(session) -> None:
    data = read_tlog(session[0])
    episode = tlog_to_episode(data, counts_per_rev=4096, dt=0.002)
    assert np.array_equal(episode.states[np.array(RECEIVED), 0], data.theta_counts * STEP / 2)
    assert episode.dt == 0.002 and episode.times[-1] == pytest.approx(29 * 0.002)


def test_two_sessions_in_one_log_are_refused(tmp_path) -> None:
    first, second, path = tmp_path / "a.tlog", tmp_path / "b.tlog", tmp_path / "twice.tlog"
    record_session(first, received=[0, 1, 2])
    record_session(second, received=[0, 1, 2])
    # The writer never appends; two logs joined by hand hold two device power-ups.
    path.write_bytes(first.read_bytes() + second.read_bytes())
    data = read_tlog(path)
    assert list(data.state_seq) == [0, 1, 2, 0, 1, 2]
    with pytest.raises(ValueError, match="more than one device session"):
        tlog_to_episode(data)


# --------------------------------------------------------------------- damaged files
def records_of(path: Path) -> list[bytes]:
    """The records of a clean .tlog (8-byte time + frame), split by the frames' lengths."""
    raw, out, at = path.read_bytes(), [], 0
    while at < len(raw):
        size = 8 + 12 + raw[at + 9]  # time, header + CRC, payload (LEN is byte 1 of the frame)
        out.append(raw[at : at + size])
        at += size
    return out


@pytest.mark.parametrize("keep", [0, 3, 8, 9, 11, 25, -1])
def test_a_cut_off_last_record_is_tolerated(session, tmp_path, keep) -> None:
    records = records_of(session[0])
    last = records[-1]
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(b"".join(records[:-1]) + last[: keep % len(last)])
    data = read_tlog(cut)
    assert data.truncated == (keep != 0)
    assert data.records == len(records) - 1
    assert list(data.command_seq) == list(range(1, len(RECEIVED)))  # all but the last command


def test_a_cut_inside_the_first_record_of_its_type_is_tolerated(tmp_path) -> None:
    """pymavlink's mmap reader (mavlink_connection on a file) raises on this one."""
    path = tmp_path / "fault.tlog"
    record_session(path, received=[0, 1], fault=True)  # the fault is the last record
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(path.read_bytes()[:-20])
    data = read_tlog(cut)
    assert data.truncated and len(data.fault_code) == 0 and list(data.state_seq) == [0, 1]


def test_a_damaged_record_is_refused_unless_not_strict(session, tmp_path) -> None:
    records = records_of(session[0])
    bad = bytearray(records[10])
    bad[8 + 12] ^= 0x40  # a payload byte: the CRC fails
    damaged = tmp_path / "damaged.tlog"
    damaged.write_bytes(b"".join(records[:10]) + bytes(bad) + b"".join(records[11:]))
    with pytest.raises(ValueError, match="damaged: 1 bad record"):
        read_tlog(damaged)
    data = read_tlog(damaged, strict=False)
    assert data.bad_records == 1 and data.records == len(records) - 1
    assert not data.truncated


def test_an_implausible_host_time_is_refused(session, tmp_path) -> None:
    records = records_of(session[0])
    bad = bytearray(records[10])
    bad[0] ^= 0x10  # the top byte of the time: years away
    damaged = tmp_path / "time.tlog"
    damaged.write_bytes(b"".join(records[:10]) + bytes(bad) + b"".join(records[11:]))
    with pytest.raises(ValueError, match="implausible host time"):
        read_tlog(damaged)
    assert read_tlog(damaged, strict=False).bad_records == 1


def test_missing_empty_and_foreign_files_are_refused(session, tmp_path) -> None:
    with pytest.raises(ValueError, match=r"no \.tlog at"):
        read_tlog(tmp_path / "nothing.tlog")
    (tmp_path / "empty.tlog").write_bytes(b"")
    with pytest.raises(ValueError, match="empty"):
        read_tlog(tmp_path / "empty.tlog")
    (tmp_path / "notes.tlog").write_text("not a log\n" * 100)
    with pytest.raises(ValueError, match=r"not a \.tlog"):
        read_tlog(tmp_path / "notes.tlog")
    (tmp_path / "noise.tlog").write_bytes(np.random.default_rng(0).bytes(5000))
    with pytest.raises(ValueError, match=r"not a \.tlog|damaged"):
        read_tlog(tmp_path / "noise.tlog")
    # a raw MAVLink stream without the timestamps is no .tlog either
    frames = b"".join(r[8:] for r in records_of(session[0]))
    (tmp_path / "raw.tlog").write_bytes(frames)
    with pytest.raises(ValueError, match=r"not a \.tlog|damaged"):
        read_tlog(tmp_path / "raw.tlog")


def test_a_log_of_another_mavlink_dialect_is_named_as_such(tmp_path) -> None:
    # An autopilot's log (MAVLink's common dialect: heartbeats and attitudes, written as a
    # .tlog is, an 8-byte host time before each frame): not "damaged", not a ctrlbox rig's.
    import struct

    from pymavlink.dialects.v20 import common

    mav = common.MAVLink(None)
    out = bytearray()
    for i in range(20):
        for msg in (
            common.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3),
            common.MAVLink_attitude_message(i, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0),
        ):
            out += struct.pack(">Q", 1_700_000_000_000_000 + 4000 * i) + msg.pack(mav)
    (tmp_path / "autopilot.tlog").write_bytes(bytes(out))
    with pytest.raises(
        ValueError, match=r"not a ctrlbox rig's log: 20 of its records .*\(ids 30\)"
    ):
        read_tlog(tmp_path / "autopilot.tlog")


# --------------------------------------------------------------------- replay
def test_replay_tlog_opens_a_readable_recording(session, monkeypatch) -> None:
    opened = {}

    def fake_replay(path, web=False) -> None:  # no viewer: read what it would have shown
        recording.check_recording(path)
        opened.update(path=Path(path), web=web)
        opened["theta"] = recording.read_scalars(path, "/state/theta")
        opened["command"] = recording.read_scalars(path, "/input/command")

    monkeypatch.setattr(recording, "replay", fake_replay)
    tlog.replay_tlog(session[0], web=True)
    episode = tlog_to_episode(read_tlog(session[0]))
    steps, theta = opened["theta"]
    assert np.array_equal(steps, np.arange(episode.steps))
    assert np.array_equal(theta, episode.states[:-1, 0])
    assert np.array_equal(opened["command"][1], episode.actions)
    assert opened["web"] is True and opened["path"].suffix == ".rrd"
    assert not opened["path"].exists()  # a temporary file, removed after the viewer closed


def test_replay_tlog_refuses_a_bad_file_before_any_viewer(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(recording, "replay", lambda *a, **k: pytest.fail("viewer started"))
    (tmp_path / "bad.tlog").write_text("nope")
    with pytest.raises(ValueError):
        tlog.replay_tlog(tmp_path / "bad.tlog")
