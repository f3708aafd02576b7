"""What a result file records of its inputs: a dataset's hash that covers its data and not the
hour it was written; a commit marked dirty for changed code, not for changed results; the CPU."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from ctrlbox.analysis import records


@pytest.fixture
def dataset(tmp_path, monkeypatch):
    root = tmp_path / "ds"
    (root / "data" / "0").mkdir(parents=True)
    meta = {"total_steps": 3, "ctrlbox": {"returns": [1.0], "created": "2026-01-01T00:00:00"}}
    meta["ctrlbox"]["collect_wall_s"] = 7.8
    (root / "data" / "metadata.json").write_text(json.dumps(meta))
    (root / "data" / "0" / "part-0.arrow").write_bytes(b"\x00\x01\x02episode")
    import ctrlbox.learned.datasets as datasets

    monkeypatch.setattr(datasets, "dataset_path", lambda _id: root)
    return root


def test_a_dataset_written_again_at_another_hour_hashes_the_same(dataset):
    before = records.dataset_sha256("x")
    path = dataset / "data" / "metadata.json"
    meta = json.loads(path.read_text())
    meta["ctrlbox"].update(created="2026-12-20T11:16:26+00:00", collect_wall_s=99.0)
    path.write_text(json.dumps(meta, indent=2))  # other timings, other layout
    assert records.dataset_sha256("x") == before


def test_a_dataset_with_other_data_hashes_differently(dataset):
    before = records.dataset_sha256("x")
    (dataset / "data" / "0" / "part-0.arrow").write_bytes(b"\x00\x01\x03episode")
    changed = records.dataset_sha256("x")
    assert changed != before
    path = dataset / "data" / "metadata.json"
    meta = json.loads(path.read_text())
    meta["ctrlbox"]["returns"] = [2.0]  # what the metadata says of the data counts
    path.write_text(json.dumps(meta))
    assert records.dataset_sha256("x") != changed


def _git(root, *args):
    subprocess.run(["git", *args], cwd=root, check=True, capture_output=True)


def test_the_commit_is_dirty_for_changed_code_and_clean_for_changed_results(tmp_path):
    root = tmp_path / "repo"
    (root / "analysis" / "results").mkdir(parents=True)
    (root / "code.py").write_text("x = 1\n")
    (root / "analysis" / "results" / "cell.json").write_text("{}\n")
    _git(root, "init", "-q")
    _git(root, "add", ".")
    _git(root, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "init")
    clean = records.code_version(root)["git_commit"]
    assert len(clean) == 40 and "dirty" not in clean
    (root / "analysis" / "results" / "cell.json").write_text('{"mean": 1}\n')
    assert records.code_version(root)["git_commit"] == clean  # a result changed: still clean
    (root / "code.py").write_text("x = 2\n")
    assert records.code_version(root)["git_commit"] == clean + "+dirty"


def test_the_cpu_is_recorded_with_its_bf16_units():
    cpu = records.code_version()["cpu"]
    flags = Path("/proc/cpuinfo").read_text()
    assert ("avx512_bf16" in cpu) == ("avx512_bf16" in flags)
    assert ("amx_bf16" in cpu) == ("amx_bf16" in flags)
