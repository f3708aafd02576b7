"""The ``hw`` target: a Furuta rig behind a serial port, driven by the same loop as the simulator.

Connecting does the handshake (heartbeat → the device's FURUTA_CONFIG). Each episode starts by
zeroing: with ``zero="rest"`` (the default) the host waits until both encoders are still and takes
that pose as the origin, so the arm must be centred by hand and the pendulum hanging; with
``zero="device"`` the device's counts since power-up are used as they are (power up in that pose).
Then each :meth:`HwTarget.step` sends the command and waits for the device's next FURUTA_STATE,
so the device's samples pace the loop; rates come from the core's Kalman filter, which bridges
dropped samples. The step returns the state the command led to (what the loop records) and the
filter's estimate of it (what the next command acts on): so a run's recorded states are the
device's samples in order, as its ``.tlog`` has them (measured angles, the filter's rates), and
its estimates are the filter's output.

Safety: the command passes the soft arm limit and the voltage clamp; the run stops (TargetError)
when no state arrives for ``stale_periods`` periods, when |θ| exceeds ``arm_limit``, or when the
device reports a fault; a state outside the task's box ends the episode in the loop (terminated),
which commands zero volts at once; :meth:`stop` sends zero volts with the motor disabled and is
called on every exit path. A task that starts near upright (``stabilize``)
is refused at the episode's start, before any command, when the pendulum is outside its start
region (:meth:`HwTarget.require_start`; ``ctrlbox run`` asks for it unless something swings up
first).

Stale states: the host's limit is kept below the device's watchdog (FURUTA_CONFIG.watchdog_ms),
so that the host, not the device, notices a silence first and says why. When it stops for one,
the motor is zeroed first, then the link is read a moment longer to tell a device that fell
behind real time (its states carry FURUTA_STATUS_BEHIND, as the emulators' do when the machine is
busy) from a lost link or device; the message says which, and names the option.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from array import array
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import ctrlbox.values as values
from ctrlbox.estimators import KalmanRateEstimator, quantization_std
from ctrlbox.hw.link import PROTOCOL_VERSION, DeviceFaultError, Inbox, Link, heartbeat
from ctrlbox.model import FurutaModel
from ctrlbox.results import percentiles
from ctrlbox.targets.base import Step, TargetConfig, TargetError
from ctrlbox.targets.safety import soft_arm_limit
from ctrlbox.tasks.furuta import from_upright

# The stale-state limit, in control periods: 50 = 200 ms at 250 Hz. Measured on the 2-core
# development VM with two trainings at nice 19 (and other test runs) loading both cores, load
# average 3-6, a third of the CPU time stolen by the hypervisor: a 1 ms sleep loop at nice 0 over
# 60 s woke up to 137 ms late (p99 3-11 ms; 33-126 gaps over 20 ms, 2-21 over 50 ms, 0-3 over
# 100 ms), and README's 60 s LQR run through the Python emulator saw worst state gaps of 26.7,
# 98.6 and 122.8 ms in three runs (131.6 ms in a fourth). The old 5 periods (20 ms) ended such
# runs 3 times of 3, 25 (100 ms) would have ended one of the three. 200 ms covers the worst
# stall measured with a margin, and stays 12 periods below `ctrlbox emulate`'s 250 ms watchdog
# (tests/hw/test_load.py checks it); against a stricter device watchdog the host uses less
# (stale_limit: a period below it, e.g. 11 periods = 44 ms for the firmware's 50 ms).
DEFAULT_STALE_PERIODS = 50
STALE_GRACE_S = 0.25  # after a stale stop (motor zeroed), how long to look for the device's word


def stale_limit(periods: int, dt: float, watchdog_ms: float) -> int:
    """The stale limit the host uses, in periods: ``periods``, or less where ``periods`` periods
    would not end a period before the device's watchdog trips (at least 1)."""
    below_watchdog = math.floor(watchdog_ms / 1e3 / dt + 1e-9) - 1
    return max(1, min(periods, below_watchdog))


@dataclass(frozen=True)
class HwOptions(values.Checked):
    """Options of the ``hw`` target: ``ctrlbox run --target hw --port PORT --KEY VALUE`` (each
    field a flag of ``run``; ``--target-option KEY=VALUE`` too).

    port : serial port of the rig, e.g. ``/dev/ttyACM0`` (or the link path of ``ctrlbox
        emulate``); required.
    baud : baud rate of the serial port.
    tlog : write every message in and out to this ``.tlog``; ``auto`` (the default):
        ``ctrlbox-<time>.tlog`` in the working folder; ``none``: no log.
    zero : ``rest`` (zero at rest: arm centred, pendulum hanging) or ``device`` (use the counts).
    arm_limit : stop when |θ| exceeds this, rad, in (0, π].
    stale_periods : stop when no state arrives for this many control periods (kept a period
        below the device's watchdog, see :func:`stale_limit`).
    handshake_timeout : seconds to wait for the device's configuration.
    rest_seconds : the encoders must be still this long for ``zero="rest"``.
    rest_timeout : give up zeroing after this many seconds.
    priority : the real-time (SCHED_FIFO) priority of the host's control loop during an episode,
        1-99; 0 (the default) leaves the normal scheduler. Taken where the system allows it
        (root, CAP_SYS_NICE or an rtprio limit: ``ulimit -r``), else the loop runs at normal
        priority; the summary's ``target_stats.priority`` says which. On the 2-core VM with
        other jobs at nice 0, every step of the learned demo over the period had been preempted
        (159 and 163 of 1500 over at normal priority, 1 and 9 at 10). Off by default: against
        the Python emulator on the same cores, the real-time host delays the emulator's own
        ticks (its 50 ms watchdog then tripped late in tests/hw's watchdog test).
    """

    port: str = ""
    baud: int = values.field(921600, 1, 100_000_000)
    tlog: str = "auto"
    zero: str = values.field("rest", choices=("rest", "device"))
    arm_limit: float = values.field(1.8, 0.0, math.pi, low_open=True)
    stale_periods: int = values.field(DEFAULT_STALE_PERIODS, 1, 1000)
    handshake_timeout: float = values.field(3.0, 0.0, 600.0, low_open=True)
    rest_seconds: float = values.field(0.5, 0.0, 60.0, low_open=True)
    rest_timeout: float = values.field(10.0, 0.0, 3600.0, low_open=True)
    priority: int = values.field(0, 0, 99)


@dataclass
class HwStats:
    """What the target counted, reported in the run summary."""

    states: int = 0
    missed_states: int = 0  # by FURUTA_STATE.seq
    late_states: int = 0  # states that arrived while an older one was still unread
    commands: int = 0
    faults: list[str] = field(default_factory=list)
    rtt_us: array = field(default_factory=lambda: array("d"))  # 8 bytes a step, not a float


class HwTarget:
    """A rig over a serial link (see the module docstring)."""

    name = "hw"
    paced = True
    Options = HwOptions

    def __init__(self, model: FurutaModel, dt: float, config: TargetConfig | None = None) -> None:
        config = config or TargetConfig()
        # A values.BadValueError is a ValueError: the CLI's "bad input" path, exit 2.
        self.options = values.parse(HwOptions, config.options, self.name, what="target")
        if not self.options.port:
            raise ValueError(
                "the hw target needs a serial port: --port /dev/ttyACM0 (or the "
                "link path of `ctrlbox emulate`)"
            )
        tlog = self.options.tlog
        if tlog == "auto":
            tlog = time.strftime("ctrlbox-%Y%m%d-%H%M%S.tlog")
        self.tlog_path = None if tlog.lower() in ("", "none") else tlog
        self.model = model
        self.dt = float(dt)
        self.port = self.options.port
        self.voltage_limit = min(config.voltage_limit, model.params.voltage_limit)
        self.hw = HwStats()
        try:
            self.link = Link.open(self.port, self.options.baud, tlog=self.tlog_path)
        except ConnectionError as exc:
            raise TargetError(str(exc)) from exc
        except FileExistsError as exc:
            raise ValueError(str(exc)) from exc
        self.module = self.link.module
        self.inbox = Inbox(self.link)  # the device's states, faults and word on its pace
        self._command_seq = 0
        self._sent_at: dict[int, int] = {}
        self._offsets = np.zeros(2)
        self._x = np.zeros((1, 4))  # the filter's estimate: what the controller acts on
        self._sample = np.zeros((1, 4))  # the last sample's angles, the filter's rates: recorded
        self._u = np.zeros(1)
        self._last_seq: int | None = None
        self._last_heartbeat = 0.0
        self._start_region: tuple[str, float] | None = None  # (task, most |α − π| rad)
        self._normal_sched: tuple[int, Any] | None = None  # what stop() puts back
        self.priority = 0  # the SCHED_FIFO priority of the last episode, 0: none
        self.stale_periods = self.options.stale_periods  # until the device's watchdog is known
        try:
            self.device_config = self._handshake()
        except ConnectionError as exc:
            self.link.close()
            raise TargetError(f"{exc} ({self.port})") from exc
        except BaseException:
            self.link.close()  # no open port (nor log) behind a failed handshake
            raise

    # ------------------------------------------------------------------ connection
    def _heartbeat(self) -> None:
        self.link.send(heartbeat(self.module))
        self._last_heartbeat = time.monotonic()

    def _handshake(self) -> Any:
        deadline = time.monotonic() + self.options.handshake_timeout
        next_beat = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() >= next_beat:
                self._heartbeat()
                next_beat = time.monotonic() + 0.2
            for msg in self._poll(0.05):
                if msg.get_type() == "FURUTA_CONFIG":
                    self._check_config(msg)
                    return msg
        raise TargetError(
            f"no FURUTA_CONFIG from {self.port} within {self.options.handshake_timeout:g} s: "
            "is the rig powered and its firmware speaking ctrlbox's protocol "
            "(or is `ctrlbox emulate` running)?"
        )

    def _check_config(self, cfg: Any) -> None:
        if cfg.protocol_version != PROTOCOL_VERSION:
            raise TargetError(
                f"the device speaks version {cfg.protocol_version} of ctrlbox's protocol, this "
                f"host version {PROTOCOL_VERSION}: flash the firmware of this ctrlbox "
                "(hw/firmware) or install the ctrlbox that matches the firmware"
            )
        rate = 1.0 / self.dt
        if abs(cfg.rate_hz - rate) > 0.5:
            raise TargetError(
                f"the device streams at {cfg.rate_hz} Hz but the loop runs at "
                f"{rate:g} Hz: set the device rate or the task rate to match"
            )
        self.counts_per_rev = int(cfg.counts_per_rev)
        self._rad_per_count = 2 * math.pi / self.counts_per_rev
        self.voltage_limit = min(self.voltage_limit, float(cfg.voltage_limit))
        self.watchdog_ms = int(cfg.watchdog_ms)
        asked = self.options.stale_periods
        self.stale_periods = stale_limit(asked, self.dt, self.watchdog_ms)
        if self.stale_periods < asked:
            from ctrlbox.console import err_console

            err_console.print(
                f"note: stale_periods={asked} ({asked * self.dt * 1e3:.0f} ms) is not a period "
                f"below the device's {self.watchdog_ms} ms watchdog: the host stops after "
                f"{self.stale_periods} periods ({self.stale_s * 1e3:.0f} ms) without a state",
                highlight=False,
                soft_wrap=True,
            )

    @property
    def stale_s(self) -> float:
        """The stale-state limit in use, s."""
        return self.stale_periods * self.dt

    def _wire_error(self, exc: ConnectionError | DeviceFaultError) -> TargetError:
        """The TargetError that stops a run for ``exc``: a lost link (the port named) or the
        device's fault (kept in the run's faults)."""
        if isinstance(exc, DeviceFaultError):
            self.hw.faults.append(str(exc))
            return TargetError(str(exc))
        return TargetError(f"{exc} ({self.port})")

    def _poll(self, timeout: float) -> list[Any]:
        try:
            return self.link.poll(timeout)
        except ConnectionError as exc:
            raise self._wire_error(exc) from exc

    def _next_state(self, timeout: float) -> Any:
        """The oldest unread FURUTA_STATE, waiting up to ``timeout`` s (None: none came); a lost
        link or a device's fault raise TargetError."""
        try:
            return self.inbox.next_state(timeout)
        except (ConnectionError, DeviceFaultError) as exc:
            raise self._wire_error(exc) from exc

    def _stale_stop(self, what: str) -> TargetError:
        """The error of a stop for stale states: the motor zeroed first, then why, and the option.

        ``what`` says what was waited for. A device that said it fell behind real time (BEHIND on
        its last message before the silence, or on one that arrives in the next
        ``STALE_GRACE_S``: the late states of a device catching up) is named as the cause;
        otherwise the link or the device is taken as lost.
        """
        self.stop()
        lost, behind = None, self.inbox.behind
        deadline = time.monotonic() + STALE_GRACE_S
        while not behind and lost is None:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            try:
                self.inbox.take(self.link.poll(remaining))
            except ConnectionError as exc:
                lost = str(exc)
            except DeviceFaultError:  # stopping already: the device's word on its pace is sought
                pass
            behind = behind or self.inbox.behind
        periods, watchdog = self.stale_periods, getattr(self, "watchdog_ms", None)
        most = stale_limit(1000, self.dt, watchdog) if watchdog else 1000
        limit = f"now {periods} = {periods * self.dt * 1e3:.0f} ms" + (
            f"; at most {most} below the device's {watchdog} ms watchdog" if watchdog else ""
        )
        if behind:
            return TargetError(
                f"{what}: the device fell behind real time (it said so in its states; the "
                f"machine is busy?): allow more with --target-option stale_periods=N ({limit}), "
                "or stop background jobs"
            )
        cause = f"link or device lost ({lost})" if lost else "link or device lost"
        return TargetError(
            f"{what}: {cause}; check the cable and the device (or `ctrlbox emulate`), or allow a "
            f"longer silence with --target-option stale_periods=N ({limit})"
        )

    def _drop_unread(self) -> None:
        """Read what waits on the link and drop its states (faults still raise): they were sampled
        before the episode starts, and an episode starts on a fresh state."""
        try:
            self.inbox.drop_unread()
        except (ConnectionError, DeviceFaultError) as exc:
            raise self._wire_error(exc) from exc

    # ------------------------------------------------------------------ episodes
    def _angles(self, msg: Any) -> np.ndarray:
        counts = np.array([msg.theta_counts, msg.alpha_counts], dtype=float)
        return (counts - self._offsets) * self._rad_per_count

    def _zero_at_rest(self) -> None:
        deadline = time.monotonic() + self.options.rest_timeout
        need = max(1, round(self.options.rest_seconds / self.dt))
        still, last = 0, None
        while time.monotonic() < deadline:
            msg = self._next_state(self.stale_s + 0.5)
            if msg is None:
                raise self._stale_stop(f"no state from {self.port} while zeroing")
            counts = (msg.theta_counts, msg.alpha_counts)
            still = still + 1 if counts == last else 0
            last = counts
            if still >= need:
                self._offsets = np.array(counts, dtype=float)
                return
        raise TargetError(
            f"the rig did not come to rest within {self.options.rest_timeout:g} s: centre the arm "
            "and let the pendulum hang still, or use --target-option zero=device"
        )

    def require_start(self, task: str, alpha_bound: float) -> None:
        """Refuse episodes (TargetError at :meth:`reset`, before any command) that start with the
        pendulum more than ``alpha_bound`` rad from upright: ``task`` (its name, for the message)
        holds the pendulum up and cannot swing it up."""
        self._start_region = (task, float(alpha_bound))

    def _check_start(self) -> None:
        if self._start_region is None:
            return
        task, bound = self._start_region
        off = from_upright(float(self._x[0, 1]))
        if off <= bound:
            return
        self.stop()  # nothing was commanded: the motor stays disabled at zero volts
        zeroing = (
            " with --target-option zero=device (zero=rest takes the start pose as hanging)"
            if self.options.zero == "rest"
            else ""
        )
        raise TargetError(
            f"the pendulum is {math.degrees(off):.1f}° from upright, outside the {task} task's "
            f"start region (within {math.degrees(bound):.0f}°), so the motor was not started; "
            f"put the pendulum upright{zeroing}, or swing it up first: --task swingup (-c energy "
            "--handover lqr), or --takeover-after S --expert energy+lqr"
        )

    def reset(self, x0: np.ndarray) -> np.ndarray:
        """Zero and start an episode; ``x0`` is ignored (a rig starts where it is)."""
        # Before the first state is taken: the first estimator of a process imports filterpy and
        # SciPy (0.6 s), and a state taken before that is as old when the loop starts, with the
        # device's dropped backlog a gap of some 150 states at the first step.
        # The measurement noise is the quantization of the device's encoders (FURUTA_CONFIG).
        self._estimator = KalmanRateEstimator(
            self.dt, batch_size=1, angle_std=quantization_std(self.counts_per_rev)
        )
        self._raise_priority()
        self._drop_unread()
        if self.options.zero == "rest":
            self._zero_at_rest()
            self._drop_unread()
        msg = self._next_state(self.stale_s + 0.5)
        if msg is None:
            raise self._stale_stop(f"no state from {self.port} at the episode's start")
        self._x = self._estimator.reset(self._angles(msg)[None, :])
        self._sample = self._x.copy()  # the filter starts at the measured angles, at rest
        self._check_start()
        self._last_seq = msg.seq
        self._u = np.zeros(1)
        return self._sample.copy()

    def read(self) -> np.ndarray:
        """The filter's estimate of the last state taken (at :meth:`reset`, or by the last
        :meth:`step`)."""
        return self._x

    def step(self, u: np.ndarray) -> Step:
        """One control step on the rig: the command ``u`` (1,) through the soft arm limit and the
        clamp, on the wire (with the 1 Hz host heartbeat when due), then the device's next sample
        waited for and filtered (with any that queued behind it: every sample is filtered, the
        newest acted on).

        Returns the voltage sent, the recorded state (the sample's measured angles, the filter's
        rates: as :func:`ctrlbox.hw.tlog.tlog_to_episode` rebuilds it from the log) and the
        filter's estimate. Written in one piece, out to the safety law, the wire and the filter
        once each (docs/architecture.md, "One control step").
        """
        u_motor, command = self._command(u)
        out = [command]
        if time.monotonic() - self._last_heartbeat >= 1.0:  # the protocol's 1 Hz heartbeat
            out.append(heartbeat(self.module))
            self._last_heartbeat = time.monotonic()
        self.hw.commands += 1
        try:
            states = self.inbox.exchange(out, self.stale_periods * self.dt)
        except (ConnectionError, DeviceFaultError) as exc:  # the device went away or faulted
            raise self._wire_error(exc) from exc
        self._u = u_motor
        if not states:
            raise self._stale_stop(
                f"no state from {self.port} for {self.stale_periods} periods "
                f"({self.stale_s * 1e3:.0f} ms)"
            )
        self.hw.late_states += len(states) - 1
        for msg in states:
            self.hw.states += 1
            gap = max(msg.seq - self._last_seq - 1, 0)
            for _ in range(gap):  # dropped samples: the filter predicts across them
                self._estimator.update(None, self._u)
            self.hw.missed_states += gap
            self._last_seq = msg.seq
            # The sample's angles (as _angles has them, written here: the step calls nothing of
            # this file once it has been out to the wire)
            counts = np.array([msg.theta_counts, msg.alpha_counts], dtype=float)
            z = (counts - self._offsets) * self._rad_per_count
            self._x = self._estimator.update(z[None, :], self._u)
            sent = self._sent_at.pop(msg.command_seq, None)
            if sent is not None:
                self.hw.rtt_us.append((time.perf_counter_ns() - sent) / 1e3)
            if abs(self._x[0, 0]) > self.options.arm_limit:
                raise TargetError(
                    f"arm at {self._x[0, 0]:+.2f} rad is beyond the limit "
                    f"±{self.options.arm_limit:g} rad: stopped"
                )
        self._sample = self._x.copy()
        self._sample[0, :2] = z
        return Step(u_motor, self._sample, self._x)

    def _command(self, u: np.ndarray | None) -> tuple[np.ndarray, Any]:
        """The voltage (1,) and the FURUTA_COMMAND for ``u`` (1,) through the soft arm limit and
        the clamp, motor enabled; for None, zero volts with the motor disabled (:meth:`stop`).
        Numbered and timed for the round trip."""
        if u is None:
            u_motor, enable = np.zeros(1), 0
        else:
            u_motor, enable = soft_arm_limit(self._x, u, self.voltage_limit), 1
        self._command_seq += 1
        self._sent_at[self._command_seq] = time.perf_counter_ns()
        if len(self._sent_at) > 1000:  # commands the device never echoed
            self._sent_at.pop(next(iter(self._sent_at)))
        command = self.module.MAVLink_furuta_command_message(
            self._command_seq, float(u_motor[0]), enable
        )
        return u_motor, command

    def stop(self) -> None:
        """Zero volts, motor disabled, then the normal scheduler back. Never raises (it runs on
        every exit path)."""
        # The link may already be gone; then there is nothing more to do here.
        with contextlib.suppress(Exception):
            zero, command = self._command(None)
            self.link.send(command)
            self.hw.commands += 1
            self._u = zero
            if self.link.tlog is not None:
                self.link.tlog.flush()
        with contextlib.suppress(Exception):
            self._restore_priority()

    def _raise_priority(self) -> None:
        """This thread (the loop's) to SCHED_FIFO at ``priority`` where the system allows it."""
        wanted = self.options.priority
        if not wanted or self._normal_sched is not None or not hasattr(os, "sched_setscheduler"):
            return
        normal = (os.sched_getscheduler(0), os.sched_getparam(0))
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(wanted))
        except OSError:  # not permitted: the normal scheduler it is
            self.priority = 0
            return
        self._normal_sched, self.priority = normal, wanted

    def _restore_priority(self) -> None:
        if self._normal_sched is not None:
            policy, param = self._normal_sched
            self._normal_sched = None
            os.sched_setscheduler(0, policy, param)

    def close(self) -> None:
        self.stop()
        self.link.close()

    def outputs(self) -> list[tuple[str, str]]:
        """(what, path) of the files this target wrote, for the CLI to name after the run."""
        return [("MAVLink log", self.tlog_path)] if self.tlog_path else []

    def stats(self) -> dict[str, Any]:
        """Link and target counters for the run summary."""
        return {
            **self.link.stats.as_dict(),
            "states": self.hw.states,
            "missed_states": self.hw.missed_states,
            "late_states": self.hw.late_states,
            "behind_states": self.inbox.behind_states,
            "stale_periods": self.stale_periods,
            "commands": self.hw.commands,
            "priority": self.priority,
            "faults": list(self.hw.faults),
            "rtt_us": percentiles([np.array(self.hw.rtt_us)]),
        }
