"""No helper process outlives the command that started it (ctrlbox.children).

`ctrlbox emulate --mcu` runs the simavr bench as its child, and `ctrlbox replay` the Rerun viewer.
Each test records every descendant of the command (from /proc) while it runs, ends the command
with SIGKILL, SIGTERM or SIGINT, and checks that none of those processes is alive a few seconds
later. A process counts as the same one only with the same start time (pids are reused), and a
zombie counts as dead. The MCU case skips, saying why, where avr-gcc or libsimavr are missing.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from clitools import ctrlbox, ctrlbox_command, env_wide
from hwtools import Rig, alive, cmdline, descendants, firmware_tools_missing, survivors_after

pytestmark = pytest.mark.skipif(
    not sys.platform.startswith("linux"), reason="reads /proc and relies on PR_SET_PDEATHSIG"
)

SIGNALS = [
    pytest.param(signal.SIGKILL, id="SIGKILL"),
    pytest.param(signal.SIGTERM, id="SIGTERM"),
    pytest.param(signal.SIGINT, id="SIGINT"),
]


def kill_left(kids: dict[int, str]) -> None:
    """Teardown: end what this test started and left behind (by pid, checked by start time)."""
    for pid, start in kids.items():
        if alive(pid, start):
            os.kill(pid, signal.SIGKILL)


@pytest.fixture(scope="module")
def mcu_tools() -> None:
    missing = firmware_tools_missing()
    if missing:
        pytest.skip(f"firmware tools not available ({missing}): make -C hw/firmware deps")


@pytest.mark.usefixtures("mcu_tools")
@pytest.mark.parametrize("sig", SIGNALS)
def test_the_mcu_bench_dies_with_emulate(tmp_path, sig):
    rig = Rig(tmp_path, "--mcu", "--initial", "upright")  # returns once the bench listens
    kids = descendants(rig.proc.pid)
    try:
        assert any("/bench " in cmdline(pid) for pid in kids), {p: cmdline(p) for p in kids}
        rig.proc.send_signal(sig)
        rig.proc.wait(timeout=15)  # not communicate(): a surviving bench holds the pipes open
        left = survivors_after(kids)
        assert not left, f"alive after {sig!r} of emulate: {[cmdline(p) for p in left]}"
        _, err = rig.proc.communicate(timeout=15)
        # The bench got SIGTERM (forwarded, or from the kernel): it removed its link on the way.
        assert not rig.link_path.is_symlink()
        if sig != signal.SIGKILL:  # the bench's own exit status and summary, as before
            assert rig.proc.returncode == 0, err
            assert "mcu bench:" in err and "Traceback" not in err
    finally:
        kill_left(kids)
        rig.stop()


def test_the_replay_viewer_dies_with_replay(tmp_path):
    """The viewer (a stand-in script: RERUN_CLI_PATH) of a replay killed with SIGKILL."""
    recording = tmp_path / "run.rrd"
    made = ctrlbox("run", "-c", "lqr", "--task", "stabilize", "--duration", "0.1",
                   "--record", str(recording))  # fmt: skip
    assert made.returncode == 0, made.stderr
    viewer = tmp_path / "viewer"
    viewer.write_text("#!/bin/sh\nexec sleep 120\n")
    viewer.chmod(0o755)
    env = {**env_wide(), "RERUN_CLI_PATH": str(viewer)}
    replay = subprocess.Popen(
        ctrlbox_command("replay", str(recording), "--web"),
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    kids: dict[int, str] = {}
    try:
        deadline = time.monotonic() + 60
        while not any("sleep 120" in cmdline(pid) for pid in kids):
            assert replay.poll() is None, replay.communicate()
            assert time.monotonic() < deadline, "the viewer never started"
            time.sleep(0.1)
            kids = descendants(replay.pid)
        replay.kill()
        replay.communicate(timeout=10)
        left = survivors_after(kids)
        assert not left, f"alive after SIGKILL of replay: {[cmdline(p) for p in left]}"
    finally:
        kill_left(kids)
        if replay.poll() is None:
            replay.kill()
            replay.communicate()


def test_no_child_runs_python_between_fork_and_exec():
    """No ``preexec_fn`` in the package: in a process with other threads (Rerun's reader, torch)
    Python code in the forked child can deadlock before the program starts (``replay --web``
    once hung so); the parent-death signal comes from the exec wrapper instead."""
    repo = Path(__file__).resolve().parents[2]
    rooms = ("ctrlbox", "hw", "learned", "analysis")  # the package's sources (pyproject.toml)
    sources = [p for room in rooms for p in (repo / room).rglob("*.py")]
    assert len(sources) > 50
    users = [str(p.relative_to(repo)) for p in sources if "preexec_fn=" in p.read_text("utf-8")]
    assert users == []


def test_sigusr1_prints_where_every_thread_of_a_command_is_and_it_goes_on(tmp_path):
    """`kill -USR1` to a hung command shows its threads' stacks on stderr and does not end it
    (how a test diagnoses a command that prints nothing; ctrlbox.cli._signals)."""
    rig = Rig(tmp_path)  # `ctrlbox emulate`: serves until it is signalled
    try:
        os.kill(rig.proc.pid, signal.SIGUSR1)
        time.sleep(1.0)
        assert rig.proc.poll() is None, "SIGUSR1 ended the command"
        err = rig.finish()  # SIGTERM: a clean exit still
    finally:
        rig.stop()
    assert "most recent call first" in err, err  # faulthandler's stack of the main thread
    assert 'File "' in err and "emulat" in err, err  # a frame of the emulator's own code
