"""The device emulator: a simulated Furuta rig behind a pseudo-terminal, speaking the wire protocol.

:class:`Emulator` opens a pseudo-terminal, optionally links a stable path to its slave side
(``rig -> /dev/pts/7``), and runs the plant (:class:`ctrlbox.FurutaModel`) in real time on an
absolute tick grid. Every tick it reads the host's messages, applies the last command as a
zero-order hold until the next tick, and streams FURUTA_STATE, as firmware would from power-up.
Faults can be injected (dropped states, corrupted bytes, delay, a yanked cable) to exercise the
host's side of the wire. A tick that starts over a period late (a busy machine) sends its state
with FURUTA_STATUS_BEHIND, so that a host whose states stopped can say the device fell behind.

Buffering: the emulator keeps its own slave descriptor open, so the master never sees EIO while no
host is connected, and its writes never block (a full buffer loses the frame, the device goes on).
Unread output is bounded in age: when the oldest byte waiting on the slave is older than
``backlog_s`` (no host, or a host that stopped reading), the slave's input queue is flushed, as a
device with a small transmit buffer loses old bytes. A host that opens the port therefore reads at
most ``backlog_s`` of old states (none through pyserial, which flushes its input on open).

Host sessions: a host heartbeat while no host commands is a new host's handshake (see
:meth:`Emulator._commanded`). The first heartbeat of such a handshake puts the plant back in its
configured initial state (hanging or upright, at rest, arm at 0), as an operator resets a rig
between runs, so that every run starts a fresh episode; ``keep_state=True`` keeps the plant where
the previous host left it. A handshake's repeated heartbeats (the host retries until it sees
FURUTA_CONFIG) are one session: only a command, or ``NEW_SESSION_S`` without a heartbeat, ends it.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import math
import os
import struct
import termios
import time
import tty
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ctrlbox.hw import dialect
from ctrlbox.hw.emulator_config import EmulatorConfig, EmulatorStats
from ctrlbox.hw.link import DEVICE_SYSTEM_ID, PROTOCOL_VERSION, FdStream, Link, heartbeat
from ctrlbox.loop import sleep_until

LOG_HEADER = "device_time_s,event,seq,voltage,enable\n"
log = logging.getLogger(__name__)
QUEUE_CAP = 3072  # bytes; the slave's queue length saturates at the line discipline's 4 KiB
# Heartbeats of one handshake come 0.2 s apart (hw/target.py); a heartbeat this long after the
# last one, with no command between, is another host's.
NEW_SESSION_S = 1.0


class _DeviceStream(FdStream):
    """The master side of the pty: writes never block, and may be corrupted on purpose.

    It remembers when each write ended (as a running byte count), so that the age of the oldest
    byte the host has not read yet follows from the length of the slave's input queue.
    """

    def __init__(self, fd: int, stats: EmulatorStats, corrupt: float, rng: np.random.Generator):
        super().__init__(fd)
        self.stats, self.corrupt, self.rng = stats, corrupt, rng
        self.total = 0  # bytes written since power-up
        self.writes: deque[tuple[int, int]] = deque()  # (time_ns, total after the write)

    def write(self, data: bytes) -> int:
        if self.corrupt and self.rng.random() < self.corrupt:
            frame = bytearray(data)
            frame[int(self.rng.integers(len(frame)))] ^= int(self.rng.integers(1, 256))
            data = bytes(frame)
            self.stats.frames_corrupted += 1
        try:
            written = os.write(self.fd, data)
        except OSError:  # full (BlockingIOError), or the port is gone: the frame is lost
            written = 0
        if written < len(data):
            self.stats.frames_lost += 1
        if written:
            self.total += written
            self.writes.append((time.perf_counter_ns(), self.total))
        return written

    def oldest_unread_ns(self, unread: int) -> int | None:
        """When the oldest of the last ``unread`` bytes was written (None: nothing unread)."""
        while self.writes and self.writes[0][1] <= self.total - unread:  # read completely
            self.writes.popleft()
        return self.writes[0][0] if self.writes and unread > 0 else None


class Emulator:
    """A simulated rig behind a pseudo-terminal.

    Parameters
    ----------
    config : what the rig is and which faults it injects.
    link_path : also make this path a symlink to the pty's slave (replaced atomically if it is a
        symlink already; anything else there is an error); removed on exit.
    command_log : append one CSV line per event (``device_time_s,event,seq,voltage,enable``;
        events ``command``, ``disable``, ``fault`` (a refused command), ``watchdog``), flushed at
        once. The device time is the tick at which the command was applied.
    keep_state : a new host connection finds the plant where the last host left it, instead of
        in the configured initial state (see "Host sessions" in the module docstring).
    notify : called with one line (no newline) at each new host connection, e.g. to print it.

    Examples
    --------
    >>> emu = Emulator(EmulatorConfig(initial="upright"), link_path="rig")  # doctest: +SKIP
    >>> emu.start()  # doctest: +SKIP
    '/dev/pts/7'
    >>> stats = emu.serve_forever()  # until stop() or disconnect_after  # doctest: +SKIP
    """

    def __init__(
        self,
        config: EmulatorConfig | None = None,
        link_path: str | Path | None = None,
        command_log: str | Path | None = None,
        keep_state: bool = False,
        notify: Callable[[str], None] | None = None,
    ) -> None:
        self.config = config or EmulatorConfig()
        self.keep_state = keep_state
        self.notify = notify
        self.host_sessions = 0  # new host connections (handshakes) seen
        self.link_path = Path(link_path) if link_path is not None else None
        self.command_log = Path(command_log) if command_log is not None else None
        self.m = dialect.load()
        self.stats = EmulatorStats()
        self.port: str | None = None  # the slave's device path, once started
        self.stop_reason: str | None = None  # "stopped" (stop()) or "disconnected"
        self._stopping = self._closed = False
        self._slave = -1
        self._link: Link | None = None
        self._log: Any = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> str:
        """Create the pty (and the symlink), build the plant; return the slave's path."""
        from ctrlbox import FurutaModel, FurutaParams

        cfg = self.config
        params = FurutaParams.preset(cfg.params)
        params = params.replace(voltage_limit=cfg.voltage_limit, encoder_counts=cfg.counts_per_rev)
        self.model = FurutaModel(params, backend=cfg.backend)
        drop_seed, corrupt_seed = np.random.SeedSequence(cfg.seed).spawn(2)  # independent faults
        self._drop_rng = np.random.default_rng(drop_seed)
        master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line editing: binary frames pass untouched
        # The lock marks this pty as a live emulator's, so that a second `--link` to the same
        # path can tell a live link from a stale one (see _replace_symlink).
        fcntl.flock(self._slave, fcntl.LOCK_EX | fcntl.LOCK_NB)
        self.port = os.ttyname(self._slave)
        corrupt_rng = np.random.default_rng(corrupt_seed)
        self._stream = _DeviceStream(master, self.stats, cfg.corrupt, corrupt_rng)
        self._link = Link(self._stream, system_id=DEVICE_SYSTEM_ID)
        try:
            if self.link_path is not None:
                _replace_symlink(self.link_path, self.port)
            if self.command_log is not None:
                self._log = open(self.command_log, "a", encoding="ascii")  # noqa: SIM115
                if self._log.tell() == 0:
                    self._log.write(LOG_HEADER)
                    self._log.flush()
        except BaseException:
            self.close()
            raise
        self.x = self.initial_state()
        return self.port

    def initial_state(self) -> np.ndarray:
        """The configured start: hanging or upright (plus ``alpha_offset``), at rest, arm at 0."""
        cfg = self.config
        alpha0 = (math.pi if cfg.initial == "upright" else 0.0) + cfg.alpha_offset
        return np.array([0.0, alpha0, 0.0, 0.0])

    def stop(self) -> None:
        """Ask :meth:`serve_forever` to return (safe from a signal handler or another thread)."""
        self._stopping = True

    def close(self) -> None:
        """Close the port (the host sees a hang-up), remove the symlink, close the log."""
        if self._closed:
            return
        self._closed = True
        if self.link_path is not None and self.port is not None:
            with contextlib.suppress(OSError):
                if os.readlink(self.link_path) == self.port:  # not if another emulator took it
                    os.unlink(self.link_path)
        with contextlib.suppress(OSError):
            os.close(self._slave)
        if self._link is not None:
            self._link.close()
        if self._log is not None:
            self._log.close()

    # ------------------------------------------------------------------ real time
    def serve_forever(self) -> EmulatorStats:
        """Simulate and serve until :meth:`stop` or ``disconnect_after``, then close."""
        if self.port is None:
            self.start()
        cfg, stats, link = self.config, self.stats, self._link
        assert link is not None
        clock = time.perf_counter_ns
        period_ns = round(1e9 / cfg.rate_hz)
        self._dt = period_ns / 1e9
        delay_ns, stale_ns = round(cfg.delay_ms * 1e6), round(cfg.backlog_s * 1e9)
        self._reset_device()
        delayed: deque[tuple[int, Any]] = deque()  # (due time, state message)
        t0 = next_tick = clock()
        end = t0 + round(cfg.disconnect_after * 1e9) if cfg.disconnect_after else math.inf
        tick = 0
        try:
            while not self._stopping:
                sleep_until(min(next_tick, delayed[0][0] if delayed else next_tick, end), clock)
                now = clock()
                if now >= end:
                    self.stop_reason = "disconnected"
                    break
                while delayed and delayed[0][0] <= now:
                    link.send(delayed.popleft()[1])
                    stats.states_sent += 1
                if now < next_tick:
                    continue
                late = now - next_tick
                stats.lateness_us.append(late / 1e3)
                # Behind real time: this sample leaves over a period late (FURUTA_STATUS_BEHIND).
                self.behind = late > period_ns
                if self.behind:
                    stats.missed_ticks += 1
                state = self._tick(tick, next_tick - t0)
                if state is not None and delay_ns:
                    delayed.append((next_tick + delay_ns, state))
                elif state is not None and late < stale_ns:
                    link.send(state)
                    stats.states_sent += 1
                elif state is not None:  # after a stall: catch up without a burst of old states
                    stats.states_stale += 1
                self._trim_backlog(now, stale_ns)
                tick += 1
                next_tick += period_ns
        finally:
            self.close()
        self.stop_reason = self.stop_reason or "stopped"
        return stats

    def _trim_backlog(self, now_ns: int, max_age_ns: int) -> None:
        """Flush unread output older than ``max_age_ns``: a host that opens the port reads fresh."""
        try:
            unread = struct.unpack("i", fcntl.ioctl(self._slave, termios.FIONREAD, b"\0" * 4))[0]
            oldest = self._stream.oldest_unread_ns(unread)
            if oldest is not None and (now_ns - oldest > max_age_ns or unread > QUEUE_CAP):
                termios.tcflush(self._slave, termios.TCIFLUSH)
                self.stats.backlog_flushes += 1
        except OSError:
            pass

    # ------------------------------------------------------------------ the device
    def _reset_device(self) -> None:
        self.voltage = 0.0  # applied now, V
        self.enabled = self.watchdog_tripped = self.fault = self.clamped = False
        self.behind = False  # this tick started over a period late
        self.command_seq = 0  # seq of the last command applied
        # Wall-clock time (perf_counter_ns) of the last command. The watchdog runs on the wall
        # clock, not on device time: after a stall the emulator catches up several ticks at once,
        # faster than any host could answer, and must not blame the host for that.
        self._last_command_ns: int | None = None
        self._next_heartbeat_ns = 0
        self._missed_reported = 0
        self._handshake_ns: int | None = None  # wall clock of the last handshake heartbeat

    def _tick(self, tick: int, t_ns: int) -> Any:
        """One device period at device time ``t_ns``; the state message to send (None: dropped)."""
        m, cfg = self.m, self.config
        self._handle_host(t_ns)
        last = self._last_command_ns
        silent_ns = time.perf_counter_ns() - last if last is not None else 0
        if self.enabled and last is not None and silent_ns >= cfg.watchdog_ms * 1_000_000:
            self._disable()
            self.watchdog_tripped = True
            self.stats.watchdog_trips += 1
            self._log_event(t_ns, "watchdog", self.command_seq, 0.0, 0)
            self._send_fault(t_ns, m.FURUTA_FAULT_WATCHDOG, "no command within the watchdog")
        if t_ns >= self._next_heartbeat_ns:  # 1 Hz, with the fault repeated while it lasts
            self._send_heartbeat()
            if self.watchdog_tripped:
                self._send_fault(t_ns, m.FURUTA_FAULT_WATCHDOG, "watchdog tripped")
            elif self.fault:
                self._send_fault(t_ns, m.FURUTA_FAULT_BAD_COMMAND, "bad command")
            self._next_heartbeat_ns += 1_000_000_000
            if self.stats.missed_ticks > self._missed_reported:  # tell a user dry-running
                missed = self.stats.missed_ticks - self._missed_reported
                log.warning("emulator: %d ticks started over a period late (CPU busy?)", missed)
                self._missed_reported = self.stats.missed_ticks
        to_counts = cfg.counts_per_rev / (2 * math.pi)
        state = m.MAVLink_furuta_state_message(
            t_ns // 1000,
            tick % (1 << 32),
            round(self.x[0] * to_counts),
            round(self.x[1] * to_counts),
            self.command_seq,
            self.voltage,
            self._status(),
        )
        self.x = self.model.step(self.x, self.voltage, self._dt)  # zero-order hold to next tick
        self.stats.ticks += 1
        if cfg.drop and self._drop_rng.random() < cfg.drop:
            self.stats.states_dropped += 1
            return None
        return state

    def _status(self) -> int:
        m = self.m
        flags = m.FURUTA_STATUS_MOTOR_ENABLED if self.enabled else 0
        if self.watchdog_tripped:
            flags |= m.FURUTA_STATUS_WATCHDOG_TRIPPED | m.FURUTA_STATUS_FAULT
        if self.clamped:
            flags |= m.FURUTA_STATUS_VOLTAGE_CLAMPED
        if self.fault:
            flags |= m.FURUTA_STATUS_FAULT
        if self.behind:
            flags |= m.FURUTA_STATUS_BEHIND
        return flags

    def _handle_host(self, t_ns: int) -> None:
        try:
            messages = self._link.poll(0.0)  # type: ignore[union-attr]
        except ConnectionError:  # not while we hold the slave; and never fatal to the device
            return
        for msg in messages:
            if msg.get_srcSystem() == DEVICE_SYSTEM_ID:
                continue  # our own frames, echoed by a host that left the port in cooked mode
            kind = msg.get_type()
            if kind == "HEARTBEAT" and not self._commanded(t_ns):
                cfg = self.config
                # A new host session: a latched watchdog trip or bad-command fault belongs to the
                # host that left; clear it, or the next run stops at a fault it did not cause.
                # The motor stays disabled until this host's first command enables it.
                self.watchdog_tripped = self.fault = False
                self._new_host()
                self._send_heartbeat()
                self._send(
                    self.m.MAVLink_furuta_config_message(
                        PROTOCOL_VERSION,
                        cfg.counts_per_rev,
                        min(round(cfg.rate_hz), 65535),
                        cfg.watchdog_ms,
                        cfg.voltage_limit,
                    )
                )
            elif kind == "FURUTA_COMMAND":
                self._apply_command(t_ns, msg.seq, msg.voltage, msg.enable)

    def _new_host(self) -> None:
        """A handshake heartbeat: the first of a new host's puts the plant in its initial state."""
        now, last = time.perf_counter_ns(), self._handshake_ns
        self._handshake_ns = now
        commanded_since = (
            last is not None and self._last_command_ns is not None and self._last_command_ns > last
        )
        if last is not None and now - last < NEW_SESSION_S * 1e9 and not commanded_since:
            return  # a repeated heartbeat of the same handshake
        self.host_sessions += 1
        if self.keep_state:
            line = "new host connection: state kept (--keep-state)"
        else:
            self.x = self.initial_state()
            self._disable()  # the motor is off already (no host commands); say it outright
            line = f"new host connection: state reset to {self.config.initial}"
        if self.notify is not None:
            self.notify(line)

    def _commanded(self, t_ns: int) -> bool:
        """Whether a host is in command: a command arrived within the watchdog period.

        Heartbeats are answered with FURUTA_CONFIG until the host commands; a host that connects
        after the previous one's commands stopped gets the handshake again.
        """
        last = self._last_command_ns
        silent_ns = time.perf_counter_ns() - last if last is not None else 0
        return last is not None and silent_ns < self.config.watchdog_ms * 1_000_000

    def _apply_command(self, t_ns: int, seq: int, voltage: float, enable: int) -> None:
        self.stats.commands += 1
        self._last_command_ns = time.perf_counter_ns()
        if enable == 0:
            self._disable()
            self.command_seq = seq
            self._log_event(t_ns, "disable", seq, voltage, enable)
        elif enable != 1 or not math.isfinite(voltage):
            self._disable()
            self.fault = True
            self.stats.bad_commands += 1
            self._log_event(t_ns, "fault", seq, voltage, enable)
            self._send_fault(t_ns, self.m.FURUTA_FAULT_BAD_COMMAND, f"bad command {seq}")
        else:
            limit = self.config.voltage_limit
            self.voltage = min(max(float(voltage), -limit), limit)
            self.clamped = self.voltage != voltage
            self.enabled, self.watchdog_tripped, self.fault = True, False, False
            self.command_seq = seq
            self._log_event(t_ns, "command", seq, voltage, enable)

    def _disable(self) -> None:
        self.voltage = 0.0
        self.enabled = self.clamped = False

    # ------------------------------------------------------------------ output
    def _send(self, msg: Any) -> None:
        self._link.send(msg)  # type: ignore[union-attr]

    def _send_heartbeat(self) -> None:
        self._send(heartbeat(self.m, self._status()))

    def _send_fault(self, t_ns: int, code: int, text: str) -> None:
        detail = text.encode("ascii", "replace")[:40]
        self._send(self.m.MAVLink_furuta_fault_message(t_ns // 1000, code, detail))

    def _log_event(self, t_ns: int, event: str, seq: int, voltage: float, enable: int) -> None:
        if self._log is not None:
            self._log.write(f"{t_ns / 1e9:.6f},{event},{seq},{voltage!r},{enable}\n")
            self._log.flush()


def _replace_symlink(path: Path, target: str) -> None:
    """Point the symlink ``path`` at ``target`` atomically; refuse to replace anything else."""
    if path.exists() and not path.is_symlink():
        raise FileExistsError(
            f"{path} exists and is not a symlink; refusing to replace it (choose another --link)"
        )
    # A stale link may name the very pty we were just given (the number was free again): ours.
    if path.is_symlink() and os.readlink(path) != target and held_by_emulator(path):
        raise FileExistsError(
            f"{path} is the link of a running emulator ({os.readlink(path)}): stop that one "
            "first, or choose another --link"
        )
    partial = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with contextlib.suppress(FileNotFoundError):
        partial.unlink()
    os.symlink(target, partial)
    os.replace(partial, path)


def held_by_emulator(link: Path) -> bool:
    """Whether ``link`` points at a pty that a running emulator holds (its flock is taken).

    A stale link (its emulator died) points at a pty that is gone, or that the system has given
    to someone else, who holds no such lock.
    """
    try:
        fd = os.open(link, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:
        return False
    finally:
        os.close(fd)  # closing also drops the lock we may have taken
    return False
