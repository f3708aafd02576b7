"""The README audit's fresh clone, its runner and its summary (tests/docs/test_readme_examples.py).

The clone is ``git clone --local`` of the repository's HEAD in a temporary folder; with
``CTRLBOX_README_SOURCE=worktree`` the working tree's uncommitted changes (tracked files' diff and
untracked files git does not ignore) are applied on top and committed there, in the clone only,
so that work in progress can be audited on a clean tree.
The examples run there one after another, in README order (a later one may use what an earlier
one made, as a reader's would), with this venv's ``bin`` first on PATH.

The venv's ctrlbox is an editable install of the checkout it was made from; so that the clone's
code is what runs, PYTHONPATH points at a folder holding a ``sitecustomize.py`` that maps
``ctrlbox`` and its sub-packages to the clone (``[tool.setuptools] package-dir`` of the clone's
pyproject.toml) ahead of the editable finder, and the clone fixture checks that it does. What
still comes from the venv: the third-party packages and the installed metadata (entry points,
version), so an entry point added in the clone but not installed is not seen.
Datasets go to the clone's own Minari folder (MINARI_DATASETS_PATH); ``make`` examples use this
venv (``VENV=``) and do not reinstall it (the clone's pyproject.toml is dated before its stamp).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest
from readme_examples import readme_source, tail

REPO = Path(__file__).resolve().parents[2]
RESULTS: list[tuple[str, str, str, float]] = []  # id, classification, outcome, seconds
EMULATOR_START_S = 60.0
EMULATOR_MCU_START_S = 240.0  # builds the firmware and the bench first when needed

SITECUSTOMIZE = '''\
"""tests/docs/conftest.py wrote this: ctrlbox from the clone, not the editable install."""
import importlib.util
import sys

MAPPING = {mapping!r}


class _CloneFinder:
    @classmethod
    def find_spec(cls, fullname, path=None, target=None):
        root = MAPPING.get(fullname)
        if root is None:
            return None
        return importlib.util.spec_from_file_location(
            fullname, root + "/__init__.py", submodule_search_locations=[root]
        )


sys.meta_path.insert(0, _CloneFinder)
'''


@dataclass
class Clone:
    root: Path
    env: dict[str, str]
    logs: Path
    commit: str
    make_ok: str | None  # why make examples cannot run (None: they can)

    def run(self, example) -> tuple[int | None, float, Path]:
        return run_command(self, example)

    def emulator(self, example) -> Emulator:
        return Emulator(self, example)

    def needs_missing(self, needs: tuple[str, ...]) -> str | None:
        """Why this machine cannot run an example with these needs (None: it can)."""
        for need in needs:
            if need == "vulkan":
                import viewer_deps

                found, why = viewer_deps.vulkan()
                if not found:
                    return f"needs Vulkan: {why}"
            elif need == "mcu":
                p = subprocess.run(
                    ["make", "-s", "--no-print-directory", "-C", "hw/firmware", "tools-ok"],
                    cwd=self.root,
                    capture_output=True,
                    text=True,
                )
                if p.returncode:
                    return f"needs avr-gcc and simavr: {(p.stdout + p.stderr).strip()}"
        return None


def _git(*args: str, cwd: Path = REPO, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True, **kw)


def _apply_worktree(root: Path) -> None:
    diff = _git("diff", "HEAD", "--binary").stdout
    if diff.strip():
        _git("apply", "--whitespace=nowarn", "-", cwd=root, input=diff)
    others = _git("ls-files", "--others", "--exclude-standard", "-z").stdout.decode()
    for name in filter(None, others.split("\0")):
        dest = root / name
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / name, dest)
    # committed in the clone (never in the checkout), so that it is a clean tree as a fresh
    # clone is: `grid run` refuses uncommitted code
    if _git("status", "--porcelain", cwd=root).stdout.strip():
        _git("add", "-A", cwd=root)
        _git(
            "-c", "user.name=readme audit", "-c", "user.email=readme-audit@localhost",
            "commit", "-q", "--no-verify", "-m", "working tree snapshot (tests/docs)", cwd=root,
        )  # fmt: skip


@pytest.fixture(scope="session")
def readme_clone(tmp_path_factory) -> Clone:
    base = tmp_path_factory.mktemp("readme")
    root = base / "ctrlbox"
    _git("clone", "--quiet", "--local", str(REPO), str(root))
    commit = _git("rev-parse", "HEAD", cwd=root, text=True).stdout.strip()
    if readme_source() == "worktree":
        _apply_worktree(root)
    package_dir = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"][
        "package-dir"
    ]
    mapping = {name: str(root / folder) for name, folder in package_dir.items()}
    shim = base / "shim"
    shim.mkdir()
    (shim / "sitecustomize.py").write_text(SITECUSTOMIZE.format(mapping=mapping))
    logs = base / "logs"
    logs.mkdir()
    venv = Path(sys.prefix)
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST_")}
    env.update(
        PATH=f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}",
        VIRTUAL_ENV=str(venv),
        VENV=str(venv),
        PYTHONPATH=str(shim),
        MINARI_DATASETS_PATH=str(base / "minari"),
        COLUMNS="200",
    )
    probe = subprocess.run(
        [
            str(venv / "bin" / "python"),
            "-c",
            "import sys, importlib; print('\\n'.join(importlib.import_module(m).__file__"
            " for m in sys.argv[1:]))",
            *mapping,
        ],
        cwd=base,
        env=env,
        capture_output=True,
        text=True,
    )
    assert probe.returncode == 0, probe.stderr
    for name, path in zip(mapping, probe.stdout.split(), strict=True):
        assert Path(path).is_relative_to(root), f"{name} imports from {path}, not the clone"
    stamp = venv / ".ctrlbox-installed"
    make_ok = None
    if stamp.exists():
        older = stamp.stat().st_mtime - 60
        os.utime(root / "pyproject.toml", (older, older))
    else:
        make_ok = f"no {stamp}: make would build a venv first (run `make setup`)"
    return Clone(root, env, logs, commit, make_ok)


def _stop(proc: subprocess.Popen, grace: float = 10.0) -> None:
    """End a process group this runner started (its own session), politely first."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(grace)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    except ProcessLookupError:
        pass


class Emulator:
    """A README emulator line, started in the clone in the background."""

    def __init__(self, clone: Clone, example) -> None:
        self.example = example
        self.log = clone.logs / f"L{example.line}-emulator.log"
        self.link = clone.root / example.link
        with self.log.open("ab") as out:
            self.proc = subprocess.Popen(
                ["bash", "-c", "exec " + example.command],
                cwd=clone.root,
                env=clone.env,
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        limit = EMULATOR_MCU_START_S if "mcu" in example.needs else EMULATOR_START_S
        deadline = time.monotonic() + limit
        while not os.path.lexists(self.link):
            if self.proc.poll() is not None:
                raise AssertionError(
                    f"README line {example.line}: `{example.command}` exited "
                    f"{self.proc.returncode} before {example.link} appeared:\n{tail(self.log)}"
                )
            if time.monotonic() > deadline:
                self.stop()
                raise AssertionError(
                    f"README line {example.line}: `{example.command}`: no {example.link} "
                    f"within {limit:g} s:\n{tail(self.log)}"
                )
            time.sleep(0.2)

    def stop(self) -> None:
        _stop(self.proc)

    def __enter__(self) -> Emulator:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def run_command(clone: Clone, example) -> tuple[int | None, float, Path]:
    """Run one example to its end (None: killed at its time limit): status, seconds, log."""
    log = clone.logs / f"{example.id}.log"
    start = time.monotonic()
    with log.open("wb") as out:
        proc = subprocess.Popen(
            ["bash", "-c", example.command],
            cwd=clone.root,
            env=clone.env,
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        try:
            status = proc.wait(example.timeout_s)
        except subprocess.TimeoutExpired:
            _stop(proc)
            status = None
    return status, time.monotonic() - start, log


@pytest.fixture
def readme_record(request):
    """record(classification, outcome, seconds) for the summary."""

    def record(classification: str, outcome: str, seconds: float = 0.0) -> None:
        RESULTS.append((request.node.callspec.id, classification, outcome, seconds))

    return record


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    if not RESULTS:
        return
    tr = terminalreporter
    tr.section("README examples")
    counts: dict[str, list[str]] = {}
    for ident, classification, outcome, seconds in RESULTS:
        key = outcome if outcome in ("passed", "failed") else classification
        counts.setdefault(key, []).append(ident)
        tr.write_line(f"{outcome:>8}  {seconds:7.1f} s  {ident}  [{classification}]")
    ran = len(counts.get("passed", [])) + len(counts.get("failed", []))
    parts = [f"ran {ran}"] + [f"{key} {len(ids)}" for key, ids in sorted(counts.items())]
    tr.write_line("; ".join(parts))
    for ident in counts.get("failed", []):
        tr.write_line(f"FAILED README example: {ident}")
