"""What the hardware tests share beyond their fixtures (imported by name: ``from hwtools import``;
a ``from conftest import`` would find whichever test room's conftest was imported first)."""

from __future__ import annotations

import csv
import os
import select
import signal
import subprocess
import time
from pathlib import Path

import pytest
from clitools import ctrlbox_command

from ctrlbox.hw import dialect
from ctrlbox.hw.link import DEVICE_SYSTEM_ID

# The host's stale-state limit for runs that must finish through the Python emulator: the
# default (hw/target.py: 50 periods, 200 ms, measured to ride out a loaded machine's stalls; the
# old 5 periods ended runs here, so these tests passed 25). Tests about the stale stop itself set
# their own limit.
EMULATOR_STALE: tuple[str, ...] = ()

# Wall-clock tests: the host, the emulator (or simavr) and pytest run as separate processes at
# 250 Hz on whatever machine runs the suite. A shared 2-core VM stalls now and then for tens of ms
# (60-80 ms seen on an idle one), which stops a run or loses a state through no fault of the code.
# Such a test gets two more tries (pytest-rerunfailures): what does not hang on the wall clock
# (returns, counters, the protocol, the zero command) is wrong on every try when it is wrong. The
# one-shot minute-long runs at the default stale limit are in the slow suite (make test-slow).
REALTIME = pytest.mark.flaky(reruns=2, reruns_delay=1)
SURVIVAL_S = 3.0  # how long a command's children may take to go after it


# ---------------------------------------------------------------------------- processes (/proc)
def _stat(pid: int) -> tuple[str, int, str] | None:
    """(state, parent pid, start time) of ``pid`` from /proc, None if there is no such process."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()  # after "pid (comm) "
    return fields[0], int(fields[1]), fields[19]


def descendants(pid: int) -> dict[int, str]:
    """Every descendant of ``pid`` now: {pid: start time}."""
    parents: dict[int, list[int]] = {}
    starts: dict[int, str] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit() and (st := _stat(int(entry))) is not None:
            parents.setdefault(st[1], []).append(int(entry))
            starts[int(entry)] = st[2]
    found, todo = {}, list(parents.get(pid, []))
    while todo:
        child = todo.pop()
        found[child] = starts[child]
        todo += parents.get(child, [])
    return found


def alive(pid: int, start: str) -> bool:
    st = _stat(pid)
    return st is not None and st[2] == start and st[0] != "Z"


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def survivors_after(kids: dict[int, str]) -> list[int]:
    """The processes of ``kids`` still alive after up to ``SURVIVAL_S``."""
    deadline = time.monotonic() + SURVIVAL_S
    while True:
        left = [pid for pid, start in kids.items() if alive(pid, start)]
        if not left or time.monotonic() > deadline:
            return left
        time.sleep(0.05)


MAV = dialect.load()  # the generated MAVLink dialect module


def firmware_tools_missing() -> str | None:
    """What is missing to build the firmware and the simavr bench (None: nothing)."""
    from ctrlbox.hw.commands import FIRMWARE_DIR

    p = subprocess.run(
        ["make", "-s", "--no-print-directory", "-C", str(FIRMWARE_DIR), "tools-ok"],
        capture_output=True,
        text=True,
    )
    return None if p.returncode == 0 else (p.stdout + p.stderr).strip() or "make failed"


def encode(msgs: list, system_id: int = DEVICE_SYSTEM_ID) -> list[bytes]:
    """The frames of ``msgs`` from one sender (MAVLink seq 0, 1, 2, ...)."""
    mav = MAV.MAVLink(None, srcSystem=system_id, srcComponent=1)
    frames = []
    for msg in msgs:
        frames.append(bytes(msg.pack(mav)))
        mav.seq = (mav.seq + 1) % 256
    return frames


class Rig:
    """An emulator subprocess with its symlink and command log under ``tmp_path``."""

    def __init__(self, tmp_path: Path, *args: str) -> None:
        self.link_path = tmp_path / "rig"
        self.log_path = tmp_path / "commands.csv"
        cmd = ctrlbox_command("emulate", "--link", str(self.link_path))
        cmd += ["--command-log", str(self.log_path), *args]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        ready, _, _ = select.select([self.proc.stdout], [], [], 30.0)
        line = self.proc.stdout.readline() if ready else ""
        if not line.startswith("listening on"):
            self.proc.kill()
            raise AssertionError(f"no 'listening on' line: {line!r} {self.proc.stderr.read()}")
        self.started = time.monotonic()
        assert f"(link {self.link_path})" in line
        assert os.readlink(self.link_path) == line.split()[2]

    def log(self) -> list[dict[str, str]]:
        with open(self.log_path) as f:
            return list(csv.DictReader(f))

    def finish(self, sig: int = signal.SIGTERM) -> str:
        """Signal the emulator, check a clean exit (code 0, symlink gone); return its stderr."""
        self.proc.send_signal(sig)
        _, err = self.proc.communicate(timeout=10)
        assert self.proc.returncode == 0, err
        assert not self.link_path.is_symlink()
        return err

    def events(self) -> list[tuple[float, str, int, float, int]]:
        """(device time s, event, seq, voltage, enable) of every event in the command log."""
        if not self.log_path.exists():
            return []
        return [
            (
                float(r["device_time_s"]),
                r["event"],
                int(r["seq"]),
                float(r["voltage"]),
                int(r["enable"]),
            )
            for r in self.log()
        ]

    def stop(self) -> None:
        """End the emulator whatever its state (teardown)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.communicate(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.communicate()
