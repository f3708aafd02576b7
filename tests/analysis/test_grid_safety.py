"""The grid's safety: no worker outlives its grid (SIGKILL, SIGTERM, SIGINT, local pool and Ray),
a local Ray listens on loopback only, two grids never train one cell at once, and a folder the
grid cannot write is refused before anything trains. Real ``ctrlbox grid run`` processes on the
tiny experiment of test_grid.py."""

from __future__ import annotations

import contextlib
import ipaddress
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from clitools import ctrlbox, ctrlbox_command, env_wide
from test_grid import (
    GRID_2,
    QUICK,
    TINY,
    experiment_file,
    minari,  # noqa: F401  (the fixture, for usefixtures)
    run_grid,
)

from ctrlbox.analysis.experiment import load_experiment
from ctrlbox.analysis.grid.cells import lock_cell, running_marker, unlock_cell

psutil = pytest.importorskip("psutil")

# Cells that train far longer than a test waits (each is ended by the test's signal).
LONG = {"steps": 5000, "epochs": 3}
BC = "tiny.bc-K=4-hidden=16-n_layer=1.paper.s0"


class Grid:
    """A ``ctrlbox grid run`` in the background, its descendants noted as they appear."""

    def __init__(self, tmp_path: Path, *extra: str, exp: Path | None = None) -> None:
        self.exp = exp or experiment_file(tmp_path, GRID_2, **LONG)
        # the folders of test_grid.run_grid(..., name="results")
        self.results, self.runs = tmp_path / "results", tmp_path / "runs-results"
        self.stderr_path = tmp_path / "grid.stderr"
        cmd = ctrlbox_command(
            "grid", "run", str(self.exp), "--budget", "quick",
            "--results", str(self.results), "--runs", str(self.runs), "--allow-dirty", *extra,
        )  # fmt: skip
        with open(self.stderr_path, "w") as err:
            self.proc = subprocess.Popen(
                cmd, env=env_wide(), stdout=subprocess.DEVNULL, stderr=err, start_new_session=True
            )
        self.ps = psutil.Process(self.proc.pid)
        self.seen: dict[int, psutil.Process] = {}

    def note(self) -> None:
        with contextlib.suppress(psutil.Error):
            for child in self.ps.children(recursive=True):
                self.seen.setdefault(child.pid, child)

    def wait_for(self, ready, what: str, timeout: float = 240) -> None:
        deadline = time.monotonic() + timeout
        while not ready():
            self.note()
            assert self.proc.poll() is None, f"the grid ended ({self.proc.returncode}): {self.log}"
            assert time.monotonic() < deadline, f"no {what} after {timeout} s: {self.log}"
            time.sleep(0.1)
        self.note()

    def markers(self) -> list[Path]:
        return list(self.runs.glob(f"{QUICK}/.*.running"))

    def alive(self) -> list[str]:
        """The noted descendants still running (not zombies), as pid:name."""
        out = []
        for proc in self.seen.values():
            with contextlib.suppress(psutil.Error):
                if proc.is_running() and proc.status() != psutil.STATUS_ZOMBIE:
                    out.append(f"{proc.pid}:{proc.name()}")
        return out

    def results_written(self) -> list[Path]:
        return list(self.results.rglob("*.json"))

    @property
    def log(self) -> str:
        return self.stderr_path.read_text()

    def close(self) -> None:
        """Leave nothing behind, whatever the test found."""
        for proc in [*self.seen.values(), self.ps]:
            with contextlib.suppress(psutil.Error):
                proc.kill()
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=10)


@pytest.fixture
def grid_of(tmp_path):
    grids: list[Grid] = []

    def start(*extra: str, exp: Path | None = None) -> Grid:
        grids.append(Grid(tmp_path, *extra, exp=exp))
        return grids[-1]

    yield start
    for g in grids:
        g.close()


def ended_with_all_its_processes(g: Grid, within: float) -> None:
    """Assert the grid and every descendant it had are gone within ``within`` s, and that no
    result file appears in the seconds after."""
    deadline = time.monotonic() + within
    while (g.proc.poll() is None or g.alive()) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert g.proc.poll() is not None, "the grid did not end"
    assert not g.alive(), f"survived the grid: {g.alive()}"
    time.sleep(3)  # an orphan would write its result after the grid has gone
    assert not g.results_written()


def worker_count(g: Grid) -> int:
    count = 0
    for proc in g.seen.values():
        with contextlib.suppress(psutil.Error):
            count += proc.is_running() and "spawn_main" in " ".join(proc.cmdline())
    return count


# ---------------------------------------------------------------------- no orphans


@pytest.mark.usefixtures("minari")
@pytest.mark.parametrize(
    ("sig", "when"),
    [
        # the grid killed while its workers start, before they can ask for the kernel's signal:
        # the case that left both workers training with parent 1
        (signal.SIGKILL, "starting"),
        (signal.SIGKILL, "training"),
        (signal.SIGTERM, "training"),
        pytest.param(signal.SIGINT, "training", marks=pytest.mark.slow),  # SIGTERM's path
    ],
    ids=["SIGKILL-starting", "SIGKILL-training", "SIGTERM-training", "SIGINT-training"],
)
def test_no_worker_of_a_local_grid_outlives_it(grid_of, sig, when):
    g = grid_of("--workers", "2")
    if when == "starting":
        g.wait_for(lambda: worker_count(g) >= 2, "2 workers")
    else:
        g.wait_for(lambda: len(g.markers()) == 2, "2 cells in training")
        time.sleep(1)
    assert worker_count(g) == 2
    os.kill(g.proc.pid, sig)
    ended_with_all_its_processes(g, within=10)
    if sig != signal.SIGKILL:  # the grid ended its workers itself, and says how to go on
        assert g.proc.returncode == (143 if sig == signal.SIGTERM else 130)
        assert "interrupted: 0 cells finished and written" in g.log
        assert "Traceback" not in g.log


def _loopback(ip: str) -> bool:
    addr = ipaddress.ip_address(ip.split("%")[0])
    if isinstance(addr, ipaddress.IPv6Address) and addr.ipv4_mapped is not None:
        addr = addr.ipv4_mapped
    return addr.is_loopback


def listening(g: Grid) -> list[tuple[str, str, int]]:
    """(process, address, port) of every listening TCP socket and bound UDP socket of the grid
    and its descendants."""
    out = []
    for proc in [g.ps, *g.seen.values()]:
        with contextlib.suppress(psutil.Error):
            for conn in proc.net_connections(kind="inet"):
                udp = conn.type == socket.SOCK_DGRAM
                if conn.laddr and (conn.status == psutil.CONN_LISTEN or (udp and not conn.raddr)):
                    out.append((f"{proc.pid}:{proc.name()}", conn.laddr.ip, conn.laddr.port))
    return out


@pytest.mark.usefixtures("minari")
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_a_ray_grid_listens_on_loopback_only_and_leaves_no_process(grid_of, sig):
    pytest.importorskip("ray")
    g = grid_of("--workers", "2", "--engine", "ray")
    g.wait_for(lambda: len(g.markers()) == 2, "2 cells in training")
    time.sleep(2)  # Ray's agents are up by now
    g.note()
    names = " ".join(g.alive())
    assert "raylet" in names and "gcs_server" in names, names
    sockets = listening(g)
    assert any("raylet" in s[0] for s in sockets), sockets  # the check sees Ray's sockets
    exposed = [s for s in sockets if not _loopback(s[1])]
    assert not exposed, f"listening beyond loopback: {exposed}"
    os.kill(g.proc.pid, sig)
    # SIGTERM: the tasks cancelled, Ray shut down; SIGKILL: Ray's fate sharing and the watchdog
    ended_with_all_its_processes(g, within=20 if sig == signal.SIGTERM else 8)
    if sig == signal.SIGTERM:
        assert g.proc.returncode == 143
        assert "interrupted: 0 cells finished and written" in g.log
        assert "Traceback" not in g.log and "SIGTERM received" not in g.log


# ---------------------------------------------------------------------- one grid a cell


@pytest.mark.usefixtures("minari")
def test_a_cell_locked_by_another_process_is_skipped_naming_it(tmp_path):
    exp = experiment_file(tmp_path, GRID_2)
    (cell,) = [c for c in load_experiment(exp).cells if c.id == BC]
    ckpt = tmp_path / "runs-results" / QUICK / BC
    ckpt.parent.mkdir(parents=True)
    fd = lock_cell(ckpt)  # as a grid's worker holds it while it trains the cell
    try:
        assert running_marker(ckpt).read_text() == str(os.getpid())
        out = run_grid(exp, tmp_path, "--only", cell.id)
        assert out.returncode == 0, out.stderr  # not a failure: another grid has the cell
        line = " ".join(out.stderr.split())
        assert f"{BC} skipped: pid {os.getpid()} is training it" in line
        assert str(running_marker(ckpt)) in line
        assert not ckpt.exists()  # its checkpoint folder untouched: never made here
        assert not list((tmp_path / "results").rglob("*.json"))
    finally:
        unlock_cell(ckpt, fd)
    assert not running_marker(ckpt).exists()  # released: the next grid trains it


def test_the_lock_is_exclusive_and_goes_with_its_process(tmp_path):
    ckpt = tmp_path / "cell"
    holder = subprocess.Popen(
        [
            sys.executable, "-c",
            "import sys, time; from pathlib import Path; "
            "from ctrlbox.analysis.grid.cells import lock_cell; "
            "lock_cell(Path(sys.argv[1])); print('locked', flush=True); time.sleep(60)",
            str(ckpt),
        ],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "locked"
        from ctrlbox.analysis.grid.cells import CellBusyError

        with pytest.raises(CellBusyError) as busy:
            lock_cell(ckpt)
        assert busy.value.pid == holder.pid
        assert f"pid {holder.pid} is training it" in str(busy.value)
    finally:
        holder.kill()  # SIGKILL: no handler runs, the kernel lets the lock go
        holder.wait()
    fd = lock_cell(ckpt)  # its marker is still there, with a dead pid: the lock is free
    assert running_marker(ckpt).read_text() == str(os.getpid())
    unlock_cell(ckpt, fd)


@pytest.mark.usefixtures("minari")
@pytest.mark.slow
def test_two_grids_on_the_same_folders_train_each_cell_once(tmp_path, grid_of):
    exp = experiment_file(tmp_path, GRID_2, steps=1500, epochs=1)
    first = grid_of(exp=exp)
    first.wait_for(lambda: len(first.markers()) == 1, "the first grid's cell in training")
    second = run_grid(exp, tmp_path, name="results")  # the same folders as the first
    assert second.returncode == 0, second.stderr
    first.proc.wait(timeout=600)
    assert first.proc.returncode == 0, first.log
    dlstm = "tiny.dlstm-K=4-hidden=16-n_layer=1.paper.s0"
    # the second grid leaves the first's cell to it and trains the other; the first then finds
    # that one trained by the second (still training it, or finished)
    second_log = " ".join(second.stderr.split())
    assert f"{dlstm} skipped: pid " in second_log and "is training it" in second_log
    assert f"{BC}: " in second_log and f"{dlstm}: " not in second_log
    first_log = " ".join(first.log.split())
    assert f"{BC} skipped: " in first_log and f"{dlstm}: " in first_log
    for cell in (dlstm, BC):  # each trained once, by one grid
        assert (first.log + second.stderr).count(f"{cell}: epoch 1/1") == 1
    assert len(list((tmp_path / "results").rglob("*.json"))) == 2


# ---------------------------------------------------------------------- folders


@pytest.mark.usefixtures("minari")
@pytest.mark.parametrize("flag", ["--results", "--runs"])
def test_a_folder_the_grid_cannot_write_is_refused_before_anything_trains(tmp_path, flag):
    exp = experiment_file(tmp_path, f'[[grid]]\ndataset = "tiny"\nmodels = ["bc"]\n{TINY}\n')
    blocker = tmp_path / "a-file"  # a folder under a file cannot be made, not even by root
    blocker.write_text("")
    folders = {"--results": tmp_path / "results", "--runs": tmp_path / "runs"}
    folders[flag] = blocker / "sub"
    started = time.monotonic()
    out = ctrlbox(
        "grid", "run", str(exp), "--budget", "quick",
        "--results", str(folders["--results"]), "--runs", str(folders["--runs"]),
    )  # fmt: skip
    assert out.returncode == 2, out.stderr
    (line,) = [x for x in out.stderr.splitlines() if x.startswith("error:")]
    kind = "results" if flag == "--results" else "checkpoints"
    assert f"error: cannot write the {kind} folder {blocker / 'sub' / QUICK}" in line
    assert "(Not a directory)" in line and f"give {flag} a folder you can write to" in line
    assert "Traceback" not in out.stderr
    assert not list(tmp_path.rglob("config.json")) and not list(tmp_path.rglob("*.running"))
    assert time.monotonic() - started < 60
