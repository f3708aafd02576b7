"""A rig's own parameters as a TOML file: what ``--params FILE`` of every command reads."""

from __future__ import annotations

import json

import pytest
from clitools import ctrlbox, one_line_error

from ctrlbox.model.params import MAX_PARAMS_BYTES, FurutaParams


def test_a_file_sets_its_fields_and_the_base_preset_the_others(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text('# a heavier, longer pendulum\nbase = "quanser"\nMp = 0.030\nLp = 0.16\n')
    p = FurutaParams.preset(str(path))
    quanser = FurutaParams.preset("quanser")
    assert (p.Mp, p.Lp) == (0.030, 0.16)
    assert (p.Dr, p.Dp, p.Rm) == (quanser.Dr, quanser.Dp, quanser.Rm)
    # The inertia about the centre of mass follows the new mass and length (a thin rod).
    assert p.Jp == pytest.approx(0.030 * 0.16**2 / 12, rel=1e-12)
    assert p.Jr == quanser.Jr


def test_to_toml_reads_back_to_the_same_parameters(tmp_path):
    p = FurutaParams().replace(Mp=0.031, Dp=2e-5, encoder_counts=4096)
    path = tmp_path / "rig.toml"
    path.write_text(p.to_toml())
    assert FurutaParams.from_toml(path) == p


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("Lp = 0.129\nMp = -0.1\n", "rig.toml:2: Mp must be > 0, got -0.1"),
        ("Mx = 1\n", "rig.toml:1: unknown parameter 'Mx'; valid: base, g, Rm"),
        ('Rm = "8.4"\n', "rig.toml:1: Rm must be a number, got '8.4'"),
        ("encoder_counts = 1024.5\n", "rig.toml:1: encoder_counts must be a whole number"),
        ("Dr = nan\n", "rig.toml:1: Dr must be a finite number, got nan"),
        ('base = "qube"\n', "rig.toml:1: unknown base preset 'qube'; valid: paper, quanser"),
        ("Mp = \n", "rig.toml: not valid TOML"),
    ],
)
def test_a_bad_file_is_refused_with_its_line(tmp_path, text, message):
    path = tmp_path / "rig.toml"
    path.write_text(text)
    with pytest.raises(ValueError) as info:
        FurutaParams.preset(str(path))
    assert message in str(info.value)


def test_a_missing_a_binary_and_a_huge_file_are_refused(tmp_path):
    with pytest.raises(ValueError, match=r"cannot read parameter file .*none\.toml"):
        FurutaParams.preset(str(tmp_path / "none.toml"))
    binary = tmp_path / "b.toml"
    binary.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ValueError, match="not a text"):
        FurutaParams.preset(str(binary))
    huge = tmp_path / "h.toml"
    huge.write_text("# " + "x" * MAX_PARAMS_BYTES + "\n")
    with pytest.raises(ValueError, match="larger than a parameter file"):
        FurutaParams.preset(str(huge))
    with pytest.raises(ValueError, match=r"valid presets: paper, quanser, or a \.toml file"):
        FurutaParams.preset("qube")


def test_run_takes_a_parameter_file_and_refuses_a_bad_one_in_one_line(tmp_path):
    bad = tmp_path / "rig.toml"
    bad.write_text("Mp = -0.024\n")
    p = ctrlbox("run", "-c", "lqr", "--task", "stabilize", "--params", str(bad))
    assert p.returncode == 2 and "rig.toml:1: Mp must be > 0, got -0.024" in one_line_error(p)
    good = tmp_path / "paper.toml"
    good.write_text(FurutaParams().to_toml())
    runs = [
        ctrlbox("run", "-c", "lqr", "--task", "stabilize", "--episodes", "3", "--json", *extra)
        for extra in ((), ("--params", str(good)))
    ]
    assert all(r.returncode == 0 for r in runs), [r.stderr for r in runs]
    # The paper's own parameters written to a file run the same episodes as the preset (the
    # summaries agree but for the measured compute times).
    preset, from_file = (json.loads(r.stdout.splitlines()[-1]) for r in runs)
    timing = {"latency_us", "compute_over_period", "deadline_misses", "jitter_us"}
    assert {k: v for k, v in preset.items() if k not in timing} == {
        k: v for k, v in from_file.items() if k not in timing
    }
    assert preset["return_mean"] > 0


def test_eval_takes_a_parameter_file_as_run_does(tmp_path):
    """`eval --params`: the episodes run on the file's rig (another return than the paper's),
    and a bad file is refused with its line."""
    rig = tmp_path / "rig.toml"
    rig.write_text("Mp = 0.05\nLp = 0.2\n")
    args = ("eval", "-c", "lqr", "--task", "stabilize", "--episodes", "2", "--json")
    runs = [ctrlbox(*args, *extra) for extra in ((), ("--params", str(rig)))]
    assert all(r.returncode == 0 for r in runs), [r.stderr for r in runs]
    paper, heavy = (json.loads(r.stdout.splitlines()[-1])["returns"] for r in runs)
    assert paper != heavy and min(heavy) > 5.5  # held upright, on another plant
    rig.write_text("Lp = 0\n")
    p = ctrlbox(*args, "--params", str(rig))
    assert p.returncode == 2 and "rig.toml:1: Lp must be > 0" in one_line_error(p)
