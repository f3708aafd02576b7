"""`ctrlbox grid run --pack`: cells of one shape trained in one worker as one ensemble, each with
its own result file and checkpoint, as the same cells trained one a worker (--pack 1)."""

from __future__ import annotations

import json

import pytest
from test_grid import QUICK, TINY, experiment_file, results_of, run_grid

SEEDS_3 = f"""
[[grid]]
table = "t"
dataset = "tiny"
models = ["bc"]
seeds = [0, 1, 2]
{TINY}
"""


@pytest.fixture
def minari(dataset):
    import os

    return os.environ["MINARI_DATASETS_PATH"]


def test_a_packed_grid_writes_each_cells_result_as_alone(minari, tmp_path):
    from ctrlbox.learned.checkpoint import load_checkpoint

    exp = experiment_file(tmp_path, SEEDS_3)
    packed = run_grid(exp, tmp_path, "--pack", "2", name="packed")
    assert packed.returncode == 0, packed.stderr
    assert "3 to run in 2 packs (--pack 2)" in packed.stderr
    alone = run_grid(exp, tmp_path, "--pack", "1", name="alone")
    assert alone.returncode == 0, alone.stderr
    a, b = results_of(tmp_path / "packed"), results_of(tmp_path / "alone")
    assert set(a) == set(b) and len(a) == 3
    sizes = {}
    for cell, result in a.items():
        sizes[cell] = result.get("pack", {}).get("size", 1)
        assert "pack" not in b[cell]
        assert result["returns"] == pytest.approx(b[cell]["returns"], rel=1e-4)
        for mine, theirs in zip(result["learning_curve"], b[cell]["learning_curve"], strict=True):
            assert mine["loss"] == pytest.approx(theirs["loss"], rel=1e-4)
        if sizes[cell] == 2:  # its share of the pack's CPU time, and what the pack was
            (row,) = result["learning_curve"]
            assert row["pack_size"] == 2
            assert result["train_cpu_seconds"] == pytest.approx(row["pack_train_cpu_seconds"] / 2)
            assert cell in result["pack"]["cells"]
        load_checkpoint(tmp_path / "runs-packed" / QUICK / cell)  # a standard checkpoint
    assert sorted(sizes.values()) == [1, 2, 2]
    status = json.loads(run_grid_status(exp, tmp_path / "packed").stdout.splitlines()[-1])
    assert [r["state"] for r in status] == ["done"] * 3


def run_grid_status(exp, results):
    from clitools import ctrlbox

    return ctrlbox(
        "grid", "status", str(exp), "--budget", "quick", "--results", str(results), "--json"
    )


def test_pack_zero_is_refused(minari, tmp_path):
    exp = experiment_file(tmp_path, SEEDS_3)
    out = run_grid(exp, tmp_path, "--pack", "0")
    assert out.returncode == 2
    assert [x for x in out.stderr.splitlines() if x.startswith("error:")] == [
        "error: --pack must be at least 1 (cells a worker trains at once), got 0"
    ]
    assert not (tmp_path / "results").exists() or not list((tmp_path / "results").rglob("*.json"))
