"""Child processes that die with the command that started them.

A command's helper process (the simavr bench of ``ctrlbox emulate --mcu``, the Rerun viewer of
``ctrlbox replay``) must not outlive the command: a bench left behind keeps a core busy and holds
a pseudo-terminal that the next emulator's ``--link`` then finds taken. Three layers see to it:

- the child runs in its own process group (so the terminal's Ctrl-C reaches the parent, which
  decides, and :meth:`Child.stop` reaches the child's own children too);
- on Linux the child asks the kernel for ``PR_SET_PDEATHSIG`` before it executes its program, so
  that it gets a signal (SIGTERM: it can still clean up) when its parent dies, even of SIGKILL,
  where no handler of the parent runs; a parent that died before the request is caught by
  comparing ``getppid()``. The request is made by a small exec wrapper (:func:`dying_with_parent`),
  a fresh interpreter that calls ``prctl`` and then executes the program in its place, not by a
  ``preexec_fn``: that runs Python in the forked child of a process that may have other threads
  (Rerun's reader leaves three, torch its own), and such a child can deadlock before it executes
  anything (Python's documentation says so; ``replay --web`` hung so, printing nothing);
- the parent forwards SIGINT and SIGTERM to the group and stops it in a ``finally``.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
from collections.abc import Sequence
from typing import Any

# Run by a fresh interpreter (-I -S: no site, no environment): the parent-death signal, the check
# that the parent still lives, then the program in this process's place (same pid).
_WRAPPER = """\
import ctypes, os, sys
sig, parent = int(sys.argv[1]), int(sys.argv[2])
try:
    ctypes.CDLL("libc.so.6").prctl(1, sig, 0, 0, 0)  # PR_SET_PDEATHSIG
except (OSError, AttributeError):
    pass
if os.getppid() != parent:
    os.kill(os.getpid(), sig)
os.execv(sys.argv[3], sys.argv[3:])
"""


def dying_with_parent(argv: Sequence[str], sig: int = signal.SIGTERM) -> list[str]:
    """``argv`` run so that it gets ``sig`` when this process dies (through the exec wrapper on
    Linux; unchanged elsewhere). Raises FileNotFoundError here, as Popen would, when the program
    is not found."""
    import shutil

    argv = [os.fspath(a) for a in argv]
    program = shutil.which(argv[0])
    if program is None:
        raise FileNotFoundError(2, "No such file or directory", argv[0])
    if not sys.platform.startswith("linux"):
        return argv
    wrapper = [sys.executable, "-I", "-S", "-c", _WRAPPER, str(int(sig)), str(os.getpid())]
    return [*wrapper, program, *argv[1:]]


def child_options() -> dict[str, Any]:
    """``subprocess`` keyword arguments for a child in its own process group."""
    return {"process_group": 0}


class Child:
    """A subprocess in its own process group that dies with this process.

    ``stop()`` (also on leaving a ``with`` block) sends SIGTERM to the group, waits
    ``grace`` seconds, then SIGKILL. ``forward_signals()`` passes SIGINT and SIGTERM on to the
    group instead of acting on them here, until the returned function restores the handlers.
    """

    def __init__(self, argv: Sequence[str], grace: float = 5.0, **popen: Any) -> None:
        self.grace = grace
        self.proc = subprocess.Popen(dying_with_parent(argv), **child_options(), **popen)
        self.pid = self.proc.pid

    def __enter__(self) -> Child:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def send(self, sig: int) -> None:
        """Send ``sig`` to the child's process group, while the child is not reaped (its group
        id cannot have been given to anyone else then)."""
        if self.proc.returncode is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.pid, sig)

    def wait(self) -> int:
        return self.proc.wait()

    def stop(self) -> int:
        """End the child (SIGTERM, then SIGKILL after ``grace`` s) and its group; its status."""
        if self.proc.poll() is None:
            self.send(signal.SIGTERM)
            try:
                self.proc.wait(timeout=self.grace)
            except subprocess.TimeoutExpired:
                self.send(signal.SIGKILL)
                self.proc.wait()
        return self.proc.returncode

    def forward_signals(self, signals: Sequence[int] = (signal.SIGINT, signal.SIGTERM)):
        """Forward ``signals`` to the child's group; returns the function that restores them."""
        previous = {sig: signal.signal(sig, lambda s, f: self.send(s)) for sig in signals}

        def restore() -> None:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

        return restore


def exit_status(returncode: int) -> int:
    """A child's status as a shell gives it: 128 + N for a child ended by signal N."""
    return 128 - returncode if returncode < 0 else returncode


def live_processes() -> dict[int, tuple[int, int, str]]:
    """Every running process, from /proc: pid -> (parent pid, process group, start time).

    Zombies (and dead tasks) are left out: a zombie runs nothing, and where nothing reaps
    orphans (a container's PID 1) one can stay for good. Empty where there is no /proc.
    """
    out: dict[int, tuple[int, int, str]] = {}
    try:
        names = os.listdir("/proc")
    except OSError:
        return out
    for name in names:
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat", "rb") as f:
                fields = f.read().rsplit(b")", 1)[1].split()  # state, ppid, pgrp, ...
        except (OSError, IndexError):
            continue  # gone meanwhile
        if fields[0] not in (b"Z", b"X"):
            out[int(name)] = (int(fields[1]), int(fields[2]), fields[19].decode())
    return out
