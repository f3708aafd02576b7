"""What every file the study writes says about itself: its format's name, and what it rests on
(the code's commit and versions, the CPU and its bf16 units, a dataset's hash, a checkpoint's
weights).

The writers (the grid, the rig table, the probes, the dataset statistics) and the one reader
(:mod:`ctrlbox.analysis.result_files`) take the names from here, so neither imports the other.
"""

from __future__ import annotations

import hashlib
import json
import platform
import subprocess
from pathlib import Path
from typing import Any

from ctrlbox.doctor import BF16_FLAGS

# The "format" of each kind of file under analysis/results (a file of another format is refused).
RESULT_FORMAT = "ctrlbox-grid-result"  # a grid cell: analysis/results/<budget>/<cell>.json
RIG_FORMAT = "ctrlbox-rig-result"  # a row of the rig table: analysis/results/rig/
PROBE_FORMAT = "ctrlbox-probe"  # a probe of a trained cell: analysis/results/<budget>/probes/
STATS_FORMAT = "ctrlbox-dataset-stats"  # a dataset's statistics: analysis/results/datasets/

# Keys of a dataset's metadata.json that say when and how fast it was written, not what it holds:
# left out of its hash, so the same data collected again hash the same.
VOLATILE_METADATA = frozenset({"created", "collect_cpu_s", "collect_wall_s"})


def _stable_metadata(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _stable_metadata(v) for k, v in value.items() if k not in VOLATILE_METADATA}
    if isinstance(value, list):
        return [_stable_metadata(v) for v in value]
    return value


def dataset_sha256(dataset_id: str) -> str:
    """SHA-256 over a dataset's data: each file's relative name and contents in sorted order, a
    ``metadata.json`` as canonical JSON without its creation time and collection timings."""
    from ctrlbox.learned.datasets import dataset_path

    root = dataset_path(dataset_id) / "data"
    digest = hashlib.sha256()
    for file in sorted(p for p in root.rglob("*") if p.is_file()):
        digest.update(str(file.relative_to(root)).encode() + b"\0")
        if file.name == "metadata.json":
            try:
                meta = _stable_metadata(json.loads(file.read_text()))
                digest.update(json.dumps(meta, sort_keys=True).encode())
                continue
            except (ValueError, UnicodeDecodeError):
                pass  # not JSON: hashed as bytes, like any other file
        with open(file, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


# The committed result folders: `git status` ignores them when it decides if the code is dirty.
RESULTS_PATHSPEC = (":(exclude)analysis/results", ":(exclude)report")
# The checkout whose commit a result records (this file's package's root).
SOURCE_ROOT = Path(__file__).resolve().parent.parent


def changed_code(root: Path | None = None) -> list[str]:
    """The tracked files of the checkout at ``root`` (default :data:`SOURCE_ROOT`) that differ
    from its commit, the result folders aside; empty where it is clean or not a checkout."""
    try:
        out = subprocess.run(  # results are data, not code: their changes do not count
            ["git", "status", "--porcelain", "--untracked-files=no", "--", ".", *RESULTS_PATHSPEC],
            cwd=root or SOURCE_ROOT,
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return []
    if out.returncode:
        return []
    return [line[3:] for line in out.stdout.splitlines() if line.strip()]


def head_commit(root: Path | None = None) -> str:
    """The commit checked out at ``root`` (default :data:`SOURCE_ROOT`), or ``unknown``."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=root or SOURCE_ROOT,
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return (out.stdout.strip() if out.returncode == 0 else "") or "unknown"


def provenance(checkpoint: Path) -> dict[str, Any]:
    """What a rig or probe file rests on: the code (:func:`code_version`: commit, versions, the
    CPU and its bf16 units) and the checkpoint's weights (their SHA-256, as its config.json
    records it)."""
    from ctrlbox.learned.checkpoint import checkpoint_info

    return {
        "code": code_version(),
        "checkpoint_sha256": checkpoint_info(checkpoint)["weights_sha256"],
    }


def code_version(root: Path | None = None) -> dict[str, str]:
    """ctrlbox's and torch's versions, the CPU, and the git commit of the checkout (if it is
    one; ``+dirty`` when code differs from it, changes to the result folders aside)."""
    from importlib.metadata import PackageNotFoundError, version

    def ver(name: str) -> str:
        try:
            return version(name)
        except PackageNotFoundError:
            return "unknown"

    commit = head_commit(root)
    if commit != "unknown" and changed_code(root):
        commit += "+dirty"
    return {
        "ctrlbox": ver("ctrlbox"),
        "torch": ver("torch"),
        "python": platform.python_version(),
        "git_commit": commit,
        "cpu": cpu_model(),
    }


def cpu_model() -> str:
    """The CPU's model name and whether it has bf16 matrix units (bf16 results depend on them)."""
    name = platform.processor() or platform.machine()
    flags: set[str] = set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                name = value.strip()
            elif key.strip() == "flags":
                flags = set(value.split())
                break
    except OSError:
        pass
    units = [f for f in BF16_FLAGS if f in flags]
    return f"{name} ({', '.join(units) or 'no bf16 units'})"


def shown_path(path: Path) -> str:
    """``path`` relative to the working folder, or only its name: no machine path in a result."""
    try:
        return Path(path).resolve().relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        return f".../{Path(path).name}"
