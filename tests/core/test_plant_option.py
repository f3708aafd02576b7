"""`ctrlbox run --plant FILE`: the controller designed on --params, the simulation on another
plant (a model-mismatch study)."""

from __future__ import annotations

import json

import pytest
from clitools import ctrlbox, one_line_error

from ctrlbox.tasks import get_task

LQR = ("run", "-c", "lqr", "--task", "stabilize", "--episodes", "5", "--json")


def summary(p) -> dict:
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.splitlines()[-1])


def test_an_lqr_designed_on_the_paper_plant_fails_on_a_heavier_one_that_its_own_design_holds(
    tmp_path,
):
    heavy = tmp_path / "heavy.toml"
    heavy.write_text("# a much heavier, longer pendulum\nMp = 0.1\nLp = 0.3\n")
    ceiling = get_task("stabilize").max_return  # 6.0: upright through the whole episode
    mismatched = summary(ctrlbox(*LQR, "--plant", str(heavy)))  # designed on paper
    matched = summary(ctrlbox(*LQR, "--params", str(heavy), "--plant", str(heavy)))
    designed_there = summary(ctrlbox(*LQR, "--params", str(heavy)))  # --plant defaults to it
    # The design on the plant it runs on holds upright, as the LQR holds the paper's plant.
    assert matched["return_mean"] >= 0.95 * ceiling and not any(matched["terminated"])
    assert designed_there["returns"] == matched["returns"]
    # The paper's gains on the heavy pendulum: another, much lower return, the episodes lost.
    assert mismatched["returns"] != matched["returns"]
    assert mismatched["return_mean"] < 0.5 * matched["return_mean"]
    assert all(mismatched["terminated"])


def test_eval_takes_the_plant_too(tmp_path):
    heavy = tmp_path / "heavy.toml"
    heavy.write_text("Mp = 0.1\nLp = 0.3\n")
    args = ("eval", "-c", "lqr", "--task", "stabilize", "--episodes", "2", "--json")
    paper, mismatched = (summary(ctrlbox(*args, *extra)) for extra in ((), ("--plant", str(heavy))))
    assert mismatched["return_mean"] < 0.5 * paper["return_mean"]


def test_a_bad_plant_is_refused_in_one_line(tmp_path):
    p = ctrlbox(*LQR, "--plant", "nope")
    line = one_line_error(p)
    assert p.returncode == 2 and "unknown preset 'nope'; valid presets: paper, quanser" in line
    bad = tmp_path / "rig.toml"
    bad.write_text("Lp = 0.3\nMp = -0.1\n")
    p = ctrlbox(*LQR, "--plant", str(bad))
    assert p.returncode == 2 and "rig.toml:2: Mp must be > 0, got -0.1" in one_line_error(p)


def test_the_plant_is_refused_off_the_simulator_and_on_a_gym_task():
    p = ctrlbox(*LQR, "--plant", "quanser", "--target", "hw")
    line = one_line_error(p)
    assert p.returncode == 2 and "--plant" in line and "sim" in line and "'hw'" in line
    p = ctrlbox("run", "-c", "pendulum-energy", "--task", "pendulum", "--plant", "quanser")
    line = one_line_error(p)
    assert p.returncode == 2 and "--plant: Furuta-task options" in line


def test_the_recording_draws_the_simulated_plant(tmp_path):
    from ctrlbox.recording import read_chunks

    heavy = tmp_path / "heavy.toml"
    heavy.write_text("Mp = 0.1\nLp = 0.3\n")
    rrd = tmp_path / "run.rrd"
    p = ctrlbox(*LQR[:5], "--plant", str(heavy), "--record", str(rrd), "--duration", "0.1")
    assert p.returncode == 0, p.stderr
    (chunk,) = read_chunks(rrd, content="/rig/arm/pendulum", components="LineStrips3D:strips")
    ((strip,),) = chunk.to_record_batch().column("LineStrips3D:strips").to_pylist()
    assert strip[1][2] == pytest.approx(-0.3)  # the pendulum drawn 0.3 m long, not the paper's
