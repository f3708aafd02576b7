"""Reading a hardware run's ``.tlog`` back: arrays, an episode, a replay in the Rerun viewer.

A ``.tlog`` (written by :class:`ctrlbox.hw.link.TlogWriter`) is a sequence of records, each the
host's time (8 bytes, big-endian µs since the Unix epoch) followed by one raw MAVLink 2 frame:
every state and fault the host received, every command and heartbeat it sent. It is read here
with pymavlink's own log reader, so what ctrlbox reads is what pymavlink's tools read.

What is refused (ValueError) and what is tolerated:

- a missing or empty file, or one without a single valid record (not a ``.tlog``): refused;
- a damaged record inside the log (a frame whose CRC fails, bytes that are no frame, a message
  id outside the dialect, a host time more than 3 days from the log's median, which is
  pymavlink's own plausibility window): refused, unless ``strict=False``, which skips such
  records and counts them in :attr:`TlogData.bad_records`;
- a cut-off last record (the run was killed while writing it): tolerated; its bytes are ignored
  and :attr:`TlogData.truncated` is set.

``ctrlbox replay run.tlog`` calls :func:`replay_tlog` (entry point ``.tlog`` in the group
``ctrlbox.replayers``).
"""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ctrlbox.hw import dialect
from ctrlbox.results import EpisodeResult

MAX_CLOCK_JUMP_US = 3 * 24 * 3600 * 10**6  # pymavlink's mavlogfile trusts times within 3 days
DEFAULT_COUNTS_PER_REV = 2048
DEFAULT_DT = 0.004  # s, the default control rate (250 Hz)


@dataclass
class TlogData:
    """The contents of a ``.tlog`` as arrays, each in log order (the host's time order).

    ``*_host_us`` is the host's clock (µs since the Unix epoch) when the host received (states,
    faults) or sent (commands) the message; ``*_record`` is the message's index among the valid
    records of the log, which orders states and commands against each other.

    Attributes
    ----------
    state_time_us : FURUTA_STATE.time_us, device time of the sample since power-up, µs.
    state_host_us, state_record : when the host received each state, µs; record index.
    state_seq, theta_counts, alpha_counts, state_command_seq, state_status : integer fields.
    state_voltage : the voltage the device applied at the sample, V.
    command_host_us, command_record : when the host sent each FURUTA_COMMAND, µs; record index.
    command_seq, command_voltage, command_enable : its fields (voltage in V).
    fault_host_us, fault_time_us, fault_code, fault_text : FURUTA_FAULT (device time in µs).
    config : the fields of the last FURUTA_CONFIG, or None when the log holds none.
    records : number of valid records.
    bad_records : damaged records (or runs of stray bytes) skipped; 0 with ``strict=True``.
    truncated : the last record was cut off and ignored.
    """

    path: Path
    state_time_us: np.ndarray
    state_host_us: np.ndarray
    state_record: np.ndarray
    state_seq: np.ndarray
    theta_counts: np.ndarray
    alpha_counts: np.ndarray
    state_command_seq: np.ndarray
    state_voltage: np.ndarray
    state_status: np.ndarray
    command_host_us: np.ndarray
    command_record: np.ndarray
    command_seq: np.ndarray
    command_voltage: np.ndarray
    command_enable: np.ndarray
    fault_host_us: np.ndarray
    fault_time_us: np.ndarray
    fault_code: np.ndarray
    fault_text: list[str] = field(default_factory=list)
    config: dict[str, float] | None = None
    records: int = 0
    bad_records: int = 0
    truncated: bool = False


# message type -> (prefix of its host_us/record arrays, [(field, array, dtype), ...])
_COLUMNS: dict[str, tuple[str, list[tuple[str, str, type]]]] = {
    "FURUTA_STATE": (
        "state",
        [
            ("time_us", "state_time_us", np.int64),
            ("seq", "state_seq", np.int64),
            ("theta_counts", "theta_counts", np.int64),
            ("alpha_counts", "alpha_counts", np.int64),
            ("command_seq", "state_command_seq", np.int64),
            ("voltage", "state_voltage", np.float64),
            ("status", "state_status", np.int64),
        ],
    ),
    "FURUTA_COMMAND": (
        "command",
        [
            ("seq", "command_seq", np.int64),
            ("voltage", "command_voltage", np.float64),
            ("enable", "command_enable", np.int64),
        ],
    ),
    "FURUTA_FAULT": (
        "fault",
        [("time_us", "fault_time_us", np.int64), ("code", "fault_code", np.int64)],
    ),
}


@contextlib.contextmanager
def _mavutil_with_our_dialect() -> Iterator[Any]:
    """``pymavlink.mavutil`` with our dialect selected; its previous dialect is restored after.

    ``mavutil.set_dialect`` picks ``pymavlink.dialects.v20.<name>`` only while ``MAVLINK20`` is
    in the environment (else v10, where it tries to generate ours from pymavlink's own XML
    folder and fails); :func:`ctrlbox.hw.dialect.load` registered our module under that name.
    """
    dialect.load()
    saved_env = os.environ.get("MAVLINK20")
    os.environ["MAVLINK20"] = "1"
    try:
        from pymavlink import mavutil

        # (a log file also makes itself mavutil's "current connection", mavfile_global)
        saved = mavutil.mavlink, mavutil.current_dialect, mavutil.mavfile_global
        try:
            mavutil.set_dialect(dialect.DIALECT)
            yield mavutil
        finally:
            mavutil.mavlink, mavutil.current_dialect, mavutil.mavfile_global = saved
    finally:
        if saved_env is None:
            os.environ.pop("MAVLINK20", None)
        else:
            os.environ["MAVLINK20"] = saved_env


def read_tlog(path: str | Path, strict: bool = True) -> TlogData:
    """Read a ``.tlog`` into arrays (the module docstring says what is refused).

    Parameters
    ----------
    path : the ``.tlog`` file.
    strict : refuse a log with a damaged record; with False, skip and count such records.

    Raises
    ------
    ValueError : a missing, empty or damaged file, or one that is not a ``.tlog``.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no .tlog at {path}")
    size = path.stat().st_size
    if size == 0:
        raise ValueError(f"{path} is empty: a .tlog holds at least one record")
    known = dialect.load().mavlink_map

    records: list[tuple[int, Any]] = []  # (host time µs, message)
    problems: list[str] = []
    foreign: set[int] = set()  # message ids of frames the rig's dialect does not know
    foreign_frames = 0
    consumed = 0  # bytes of the records returned (timestamp + frame)
    with _mavutil_with_our_dialect() as mavutil:
        # Not mavutil.mavlink_connection(path): for a file it returns a mavmmaplog, whose index
        # raises AttributeError on a log cut inside the first record of a message type.
        log = mavutil.mavlogfile(str(path), robust_parsing=True)
        try:
            while (msg := log.recv_msg()) is not None:
                consumed += 8 + len(msg.get_msgbuf())
                if msg.get_msgId() in known:  # BAD_DATA is -1; an unknown id has no CRC check
                    records.append((round(msg._timestamp * 1e6), msg))
                else:
                    name = msg.get_type()
                    problems.append(f"{name} ({getattr(msg, 'reason', 'unknown id')})")
                    if name.startswith("UNKNOWN_") and name[8:].isdigit():  # a whole frame
                        foreign.add(int(name[8:]))  # of an id the dialect lacks
                        foreign_frames += 1
            leftover = log.mav.buf_len()  # a frame begun but not finished at the end of file
        finally:
            log.close()

    if records:
        median = int(np.median([t for t, _ in records]))
        for t, msg in records:
            if abs(t - median) > MAX_CLOCK_JUMP_US:
                problems.append(f"{msg.get_type()} at an implausible host time ({t} µs)")
        records = [(t, m) for t, m in records if abs(t - median) <= MAX_CLOCK_JUMP_US]
    # A log of another MAVLink dialect (an autopilot's): whole frames of ids ours lacks, and
    # no state of a rig: said so, instead of "damaged" or "not a .tlog".
    stateless = not any(m.get_type() == "FURUTA_STATE" for _, m in records)
    if foreign and foreign_frames == len(problems) and stateless:
        ids = ", ".join(map(str, sorted(foreign)[:5])) + (", …" if len(foreign) > 5 else "")
        raise ValueError(
            f"{path} is not a ctrlbox rig's log: {foreign_frames} of its records are MAVLink "
            f"messages of another dialect (ids {ids}) and none is a FURUTA_STATE; a rig's "
            "messages are in hw/PROTOCOL.md"
        )
    if not records:
        raise ValueError(f"{path} is not a .tlog: no valid MAVLink record in its {size} bytes")
    if problems and strict:
        raise ValueError(
            f"{path} is damaged: {len(problems)} bad record(s), the first: {problems[0]}; "
            "read_tlog(path, strict=False) skips them"
        )
    # Without damage every byte belongs to a record; bytes left over are a cut-off last record
    # (a timestamp cut short is dropped by pymavlink without a trace, hence the byte count).
    truncated = leftover > 0 or (not problems and consumed < size)
    return _collect(path, records, bad=len(problems), truncated=truncated)


def _collect(path: Path, records: list[tuple[int, Any]], bad: int, truncated: bool) -> TlogData:
    """The arrays of TlogData from (host time, message) records."""
    rows: dict[str, list[Any]] = {}
    texts: list[str] = []
    config = None
    for index, (host_us, msg) in enumerate(records):
        kind = msg.get_type()
        if kind == "FURUTA_CONFIG":
            config = {name: getattr(msg, name) for name in msg.get_fieldnames()}
        if kind not in _COLUMNS:
            continue
        prefix, columns = _COLUMNS[kind]
        rows.setdefault(f"{prefix}_host_us", []).append(host_us)
        rows.setdefault(f"{prefix}_record", []).append(index)
        for name, array, _ in columns:
            rows.setdefault(array, []).append(getattr(msg, name))
        if kind == "FURUTA_FAULT":
            texts.append(msg.text)
    arrays = {}
    for prefix, columns in _COLUMNS.values():
        arrays[f"{prefix}_host_us"] = np.asarray(rows.get(f"{prefix}_host_us", []), np.int64)
        if prefix != "fault":
            arrays[f"{prefix}_record"] = np.asarray(rows.get(f"{prefix}_record", []), np.int64)
        for _, array, dtype in columns:
            arrays[array] = np.asarray(rows.get(array, []), dtype=dtype)
    return TlogData(
        path=path,
        **arrays,
        fault_text=texts,
        config=config,
        records=len(records),
        bad_records=bad,
        truncated=truncated,
    )


def round_trip_us(data: TlogData) -> np.ndarray:
    """Round-trip times, µs: from sending each command to the first state that echoes its seq.

    Commands no state echoes (lost, or the last ones) are left out.
    """
    sent = dict(zip(data.command_seq.tolist(), data.command_host_us.tolist(), strict=True))
    seen: set[int] = set()
    rtt = []
    for echo, host_us in zip(data.state_command_seq.tolist(), data.state_host_us, strict=True):
        if echo in sent and echo not in seen:
            seen.add(echo)
            rtt.append(host_us - sent[echo])
    return np.asarray(rtt, dtype=np.int64)


def log_rate(data: TlogData) -> tuple[int, float]:
    """(encoder counts per revolution, control period s) from the log's FURUTA_CONFIG, else
    2048 counts and 4 ms."""
    config = data.config or {}
    counts = int(config.get("counts_per_rev") or DEFAULT_COUNTS_PER_REV)
    dt = 1.0 / config["rate_hz"] if config.get("rate_hz") else DEFAULT_DT
    return counts, dt


def sample_rows(data: TlogData) -> np.ndarray:
    """Each state's row, ``seq − first seq`` (lost samples leave gaps).

    Raises ValueError: no state in the log, or the seq does not increase (two device sessions).
    """
    seq = data.state_seq
    if len(seq) == 0:
        raise ValueError(f"{data.path}: the log holds no FURUTA_STATE")
    back = np.flatnonzero(np.diff(seq) <= 0)
    if len(back):
        i = int(back[0])
        raise ValueError(
            f"{data.path}: state seq goes from {seq[i]} to {seq[i + 1]} (record "
            f"{data.state_record[i + 1]}): the log holds more than one device session"
        )
    return seq - seq[0]


def tlog_to_episode(
    data: TlogData, counts_per_rev: int = DEFAULT_COUNTS_PER_REV, dt: float = DEFAULT_DT
) -> EpisodeResult:
    """The log as one episode: one row per device sample, from the first state to the last.

    Row ``i`` is the sample with ``seq = first seq + i``. Angles are the encoder counts in rad
    (``counts · 2π / counts_per_rev``, zero where the device powered up); rates come from the
    core's :class:`~ctrlbox.estimators.KalmanRateEstimator`, which predicts across samples lost
    on the wire (``update(None)``): for such rows the whole state is the filter's prediction.
    ``estimates`` is the filter's output (filtered angles and rates): a reconstruction with the
    default filter, not necessarily what the controller saw.

    ``actions[i]``: the voltage the host commanded in reply to sample ``i`` (the last command
    between it and the next sample in log order, 0 V when disabled); held from the previous row
    when the host sent none (the device holds its last command), 0 V before the first.
    ``applied[i]``: the voltage the device reports in sample ``i + 1``, i.e. the command of row
    ``i`` as the device applied it, after its clamp (held across lost samples). Rewards are the
    task reward of (state, action); modes are zeros; ``terminated`` is set when the device
    reported a fault.

    Raises
    ------
    ValueError : no state in the log, or the state seq does not increase (two device sessions).
    """
    # Imported here: filterpy/scipy take most of a second, and read_tlog does not need them.
    from ctrlbox.estimators import KalmanRateEstimator
    from ctrlbox.tasks.furuta import reward

    rows = sample_rows(data)
    n = int(rows[-1]) + 1  # T + 1 samples, received or lost
    step = 2 * math.pi / counts_per_rev
    measured = np.full((n, 2), np.nan)
    measured[rows] = np.column_stack([data.theta_counts, data.alpha_counts]) * step
    received = np.zeros(n, dtype=bool)
    received[rows] = True

    kalman = KalmanRateEstimator(dt, angle_std=step / math.sqrt(12))
    estimates = np.empty((n, 4))
    estimates[0] = kalman.reset(measured[:1])[0]
    for i in range(1, n):
        estimates[i] = kalman.update(measured[i : i + 1] if received[i] else None)[0]
    states = estimates.copy()
    states[received, :2] = measured[received]

    # The command that answers a state is the last one logged after it and before the next.
    command = np.where(data.command_enable != 0, data.command_voltage, 0.0)
    answers = np.searchsorted(data.state_record, data.command_record, side="right") - 1
    replies = np.full(n, np.nan)
    for k, volts in zip(answers, command, strict=True):
        if k >= 0:
            replies[rows[k]] = volts  # in log order: the last command wins
    before = command[answers < 0]
    actions = _hold(replies, before[-1] if len(before) else 0.0)

    device = np.full(n, np.nan)
    device[rows] = data.state_voltage
    applied = _hold(device, 0.0)[1:]

    T = n - 1
    actions = actions[:T]
    return EpisodeResult(
        states=states,
        estimates=estimates[:T],
        actions=actions,
        applied=applied,
        rewards=reward(states[:T], actions, dt) if T else np.zeros(0),
        modes=np.zeros(T, dtype=np.int64),
        mode_names=("tlog",),
        terminated=bool(np.any(data.fault_code != 0)),
        dt=dt,
    )


def identification_segments(path: str | Path) -> list[Any]:
    """The log as identification data for ``ctrlbox identify`` (entry point ``.tlog`` in the
    group ``ctrlbox.logs``): one :class:`~ctrlbox.identify.logs.Segment` of the encoder angles
    (NaN where a sample was lost) and the voltage the device reports in each sample, which it
    applies until the next one (its zero-order hold; held across lost samples).

    Raises ValueError for a log :func:`read_tlog` refuses (strictly: a damaged record, a message
    of another dialect), one without states, or one of several device sessions.
    """
    from ctrlbox.identify.logs import Segment

    path = Path(path)
    data = read_tlog(path)
    counts, dt = log_rate(data)
    rows = sample_rows(data)
    n = int(rows[-1]) + 1
    step = 2 * math.pi / counts
    theta, alpha, volts = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    theta[rows] = data.theta_counts * step
    alpha[rows] = data.alpha_counts * step
    volts[rows] = data.state_voltage
    return [Segment(theta, alpha, _hold(volts, 0.0), dt, path.name)]


def _hold(values: np.ndarray, first: float) -> np.ndarray:
    """``values`` with each NaN replaced by the last value before it (``first`` at the start)."""
    held = values.copy()
    last = first
    for i, v in enumerate(held):
        if np.isnan(v):
            held[i] = last
        else:
            last = v
    return held


def replay_tlog(path: str | Path, web: bool = False, **how: Any) -> None:
    """Open a ``.tlog`` in the Rerun viewer (``ctrlbox replay run.tlog``).

    The log is converted with :func:`tlog_to_episode` (encoder resolution and control period
    from the log's FURUTA_CONFIG, else 2048 counts and 4 ms) into a temporary ``.rrd``, which
    :func:`ctrlbox.recording.replay` shows with ``web`` and ``how`` (``save``, ``screenshot``);
    it blocks until the viewer is closed.

    Raises
    ------
    ValueError : the file is missing, not a ``.tlog``, damaged, or holds no states.
    """
    from ctrlbox import recording

    path = Path(path)
    data = read_tlog(path)
    counts, dt = log_rate(data)
    episode = tlog_to_episode(data, counts_per_rev=counts, dt=dt)
    with tempfile.TemporaryDirectory(prefix="ctrlbox-tlog-") as tmp:
        rrd = Path(tmp) / f"{path.stem}.rrd"
        with recording.Recorder(rrd, recording_name=path.name) as recorder:
            recorder.log_episode(0, episode, 0)
            recorder.log_summary(summarize(data, episode))
        recording.replay(rrd, web=web, **how)


def summarize(data: TlogData, episode: EpisodeResult) -> dict[str, Any]:
    """The log's facts as a flat dict (the replay's ``/summary`` table)."""
    rtt = round_trip_us(data)
    faults = zip(data.fault_code.tolist(), data.fault_text, strict=True)
    return {
        "log": data.path.name,
        "states": len(data.state_seq),
        "lost_states": int(episode.steps + 1 - len(data.state_seq)),
        "commands": len(data.command_seq),
        "faults": [f"{code}: {text}" for code, text in faults],
        "duration_s": round(episode.steps * episode.dt, 3),
        "rtt_us_p50": float(np.percentile(rtt, 50)) if len(rtt) else None,
        "rtt_us_max": int(rtt.max()) if len(rtt) else None,
        "bad_records": data.bad_records,
        "truncated": data.truncated,
        "config": data.config,
        "return": round(episode.episode_return, 6),
    }
