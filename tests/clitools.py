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
