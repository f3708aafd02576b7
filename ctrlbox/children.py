"""Child processes that die with the command that started them.

A command's helper process (the simavr bench of ``ctrlbox emulate --mcu``, the Rerun viewer of
``ctrlbox replay``) must not outlive the command: a bench left behind keeps a core busy and holds
a pseudo-terminal that the next emulator's ``--link`` then finds taken. Three layers see to it:

- the child runs in its own process group (so the terminal's Ctrl-C reaches the parent, which
  decides, and :meth:`Child.stop` reaches the child's own children too);
- on Linux the child asks the kernel for ``PR_SET_PDEATHSIG`` before it executes its program, so
  that it gets a signal (SIGTERM: it can still clean up) when its parent dies, even of SIGKILL,
  where no handler of the parent runs; a parent that died before the request is caught by
  comparing ``getppid()``;
- the parent forwards SIGINT and SIGTERM to the group and stops it in a ``finally``.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess
import sys
from collections.abc import Callable, Sequence
from typing import Any

PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _prctl() -> Any:
    """libc's prctl, or None where there is none (not Linux)."""
    if not sys.platform.startswith("linux"):
        return None
    try:  # glibc's soname; no find_library, which runs ldconfig in a subprocess
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
    except OSError:
        libc = ctypes.CDLL(None, use_errno=True)  # the libc this process is linked with
    return getattr(libc, "prctl", None)


def die_with_parent(sig: int = signal.SIGTERM) -> Callable[[], None]:
    """A ``preexec_fn`` that makes the child get ``sig`` when this process dies.

    Everything it needs is looked up here, before the fork: after it, the child only calls.
    """
    prctl = _prctl()
    parent = os.getpid()

    def preexec() -> None:
        if prctl is not None:
            prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
        if os.getppid() != parent:  # the parent died before the request: as if it came
            os.kill(os.getpid(), sig)

    return preexec


def child_options(sig: int = signal.SIGTERM) -> dict[str, Any]:
    """``subprocess`` keyword arguments for a child that dies with this process (own group)."""
    return {"preexec_fn": die_with_parent(sig), "process_group": 0}


class Child:
    """A subprocess in its own process group that dies with this process.

    ``stop()`` (also on leaving a ``with`` block) sends SIGTERM to the group, waits
    ``grace`` seconds, then SIGKILL. ``forward_signals()`` passes SIGINT and SIGTERM on to the
    group instead of acting on them here, until the returned function restores the handlers.
    """

    def __init__(self, argv: Sequence[str], grace: float = 5.0, **popen: Any) -> None:
        self.grace = grace
        self.proc = subprocess.Popen(list(argv), **child_options(), **popen)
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
