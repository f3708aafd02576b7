"""Running the `ctrlbox` command as a user runs it: in a subprocess (shared by every test room)."""

from __future__ import annotations

import os
import subprocess
import sys


def ctrlbox_command(*args: str) -> list[str]:
    """The command line of ``ctrlbox ARGS`` with this interpreter."""
    return [sys.executable, "-m", "ctrlbox", *args]


def env_wide() -> dict[str, str]:
    """The environment with a wide terminal, so rich does not wrap messages, and one BLAS thread."""
    return {**os.environ, "COLUMNS": "200", "OMP_NUM_THREADS": "1"}


def ctrlbox(*args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    """Run ``ctrlbox ARGS`` to its end; stdout and stderr captured as text."""
    return subprocess.run(
        ctrlbox_command(*args), capture_output=True, text=True, timeout=timeout, env=env_wide()
    )


def read_until(proc: subprocess.Popen, pattern: str, timeout: float) -> tuple[str | None, str]:
    """Read ``proc``'s stderr until the regular expression ``pattern`` matches what came: (the
    match's first group, or the whole match, or None at the deadline or at end of file; all
    that was read).

    The pipe is read as bytes (``os.read``), not by lines: a ``readline`` after ``select`` leaves
    the lines that came in the same chunk in the file object's buffer, where ``select`` cannot see
    them (a web viewer's URL line, written right after another, was lost that way).
    """
    import re
    import select
    import time

    seen = ""
    fd = proc.stderr.fileno()
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if select.select([fd], [], [], 0.5)[0]:
            chunk = os.read(fd, 65536).decode(errors="replace")
            seen += chunk
            found = re.search(pattern, seen)
            if found:
                return (found.group(1) if found.groups() else found.group(0)), seen
            if not chunk:  # end of file
                break
        elif proc.poll() is not None:
            break
    return None, seen


def one_line_error(result: subprocess.CompletedProcess | str) -> str:
    """The one ``error:`` line of a command's stderr (a result or the text), asserting there is
    exactly one and no traceback."""
    stderr = result if isinstance(result, str) else result.stderr
    assert "Traceback" not in stderr, stderr
    errors = [line for line in stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, stderr
    return errors[0]
