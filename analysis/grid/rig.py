"""The paper's real-system table, run on the emulated rig: a learned checkpoint drives the Furuta
pendulum through ``--target hw`` over the serial protocol (MAVLink 2 on a pseudo-terminal), in
real time, one episode a fresh emulator (a rig is reset by hand; the emulator by a restart).

The rows come from the experiment file's ``[[rig]]`` tables; each names the grid cell whose
checkpoint it runs, and the seeds of that cell to run (``seeds``, default the cell's own).
``ctrlbox grid rig`` writes ``RESULTS/rig/ROW.sSEED.json`` a row and seed: the returns, the loop's
deadline misses and the states the link lost, and the commands that made them.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from ctrlbox.analysis.experiment import row_seeds
from ctrlbox.analysis.records import RIG_FORMAT, provenance, shown_path
from ctrlbox.atomic import write_json

START_TIMEOUT_S = 60.0


def slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")


def _ctrlbox() -> list[str]:
    return [sys.executable, "-m", "ctrlbox"]


def _start_emulator(link: Path, initial: str, alpha_offset: float) -> subprocess.Popen:
    link.unlink(missing_ok=True)
    cmd = [*_ctrlbox(), "emulate", "--link", str(link), "--initial", initial]
    cmd += ["--alpha-offset", f"{alpha_offset:.6f}"]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, start_new_session=True
    )
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the emulator exited ({proc.returncode}) before it listened")
        if link.exists():
            return proc
        time.sleep(0.05)
    _stop(proc)
    raise RuntimeError(f"the emulator did not listen within {START_TIMEOUT_S:.0f} s")


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def run_row(
    row: dict[str, Any],
    checkpoint: Path,
    episodes: int,
    seed: int = 0,
    on_episode=None,
    cell_seed: int | None = None,
) -> dict[str, Any]:
    """Run one rig row for ``episodes`` episodes with the checkpoint of the row's cell at
    ``cell_seed`` (default: the row's first seed); the summary (not yet written). ``seed``
    draws the emulator's start offsets: the same for every cell seed, so seeds are paired."""
    cell_seed = row_seeds(row)[0] if cell_seed is None else cell_seed
    rng = np.random.default_rng([seed, 7])
    initial = row.get("initial", "hanging")
    returns, misses, lost, steps, loads = [], [], [], [], []
    run_args = ["run", "-c", row["controller"], "--checkpoint", str(checkpoint)]
    run_args += ["--task", row["task"], "--target", "hw", *row.get("args", [])]
    run_args += ["--target-option", "tlog=none", "--json"]
    with tempfile.TemporaryDirectory(prefix="ctrlbox-rig-") as tmp:
        link = Path(tmp) / "rig"
        for i in range(episodes):
            # a rig is never exactly at rest where it was left: N(0, 0.01) rad on the pendulum
            offset = float(rng.normal(0.0, 0.01))
            loads.append(os.getloadavg()[0])  # what else the machine ran: a real-time run's context
            emulator = _start_emulator(link, initial, offset)
            try:
                out = subprocess.run(
                    [*_ctrlbox(), *run_args, "--port", str(link)],
                    capture_output=True,
                    text=True,
                    timeout=120,
                )
            finally:
                _stop(emulator)
            try:
                summary = json.loads(out.stdout.strip().splitlines()[-1])
            except (IndexError, json.JSONDecodeError):
                raise RuntimeError(
                    f"episode {i}: ctrlbox run gave no summary (exit {out.returncode}): "
                    f"{out.stderr.strip()[-300:]}"
                ) from None
            returns.append(float(summary["returns"][0]))
            misses.append(int(summary.get("deadline_misses", 0)))
            stats = summary.get("target_stats", {})
            lost.append(int(stats.get("missed_states", 0)))
            steps.append(int(summary["steps"][0]))
            if on_episode is not None:
                on_episode(i, returns[-1])
    shown = [
        shown_path(checkpoint) if a == str(checkpoint) else a for a in run_args
    ]  # no path of this machine in a committed file
    command = " ".join(["ctrlbox", *shown, "--port", "rig"])

    return {
        "format": RIG_FORMAT,
        "row": row["row"],
        "order": row.get("order", 0),
        "cell": row["cells"].get(cell_seed, row["cell"]),
        "seed": cell_seed,
        "paper": row.get("paper", "—"),
        "command": command,
        "emulator": f"ctrlbox emulate --link rig --initial {initial} --alpha-offset N(0, 0.01)",
        "episodes": episodes,
        "returns": returns,
        "mean": float(np.mean(returns)),
        "std": float(np.std(returns)),
        "steps": steps,
        "deadline_misses": misses,
        "missed_states": lost,
        "load_average": loads,  # the host's 1-minute load average at each episode's start
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
        **provenance(checkpoint),  # the commit, the CPU, the weights it ran
    }


def row_path(results: Path, row: str, seed: int) -> Path:
    return results / "rig" / f"{slug(row)}.s{seed}.json"


def read_row(results: Path, row: str, seed: int) -> dict[str, Any] | None:
    """The result of ``row`` at ``seed`` if one was written, else None; a damaged one raises
    :class:`~ctrlbox.analysis.result_files.DamagedFileError` (what is wrong with it)."""
    from ctrlbox.analysis.result_files import load_rig

    return load_rig(row_path(results, row, seed))


def write_row(results: Path, summary: dict[str, Any]) -> Path:
    path = row_path(results, summary["row"], summary.get("seed", 0))
    write_json(path, summary, indent=1)
    return path
