"""`ctrlbox identify`: the model fitted to a rig's log recovers the rig's parameters, says how sure
it is, predicts a log it did not see, and refuses what it cannot use.

The rig is simulated with parameters away from the preset (more viscous and Coulomb friction,
a longer pendulum) and seen through encoders with noise (``--sensor-model --sensor-noise 0.5``);
the truth is the parameter file the simulation ran on: an independent reference.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from clitools import ctrlbox, one_line_error

from ctrlbox.model import FurutaParams

RIG = "Lp = 0.150\nDr = 0.0012\nDp = 3e-5\nCr = 0.0025\nCp = 0.00015\n"
NOISE_COUNTS = 0.5
# Parameters the 10 s PRBS pins to a few percent (the inertia Jr and the pendulum's damping Dp,
# each below 1 % of its joint's torques, have wider intervals: those are judged by them).
SHARP = ("Lp", "Lr", "Jp", "km", "Dr", "Cr", "Cp")


def summary(p) -> dict:
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.splitlines()[-1])


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    folder = tmp_path_factory.mktemp("identify")
    truth_file = folder / "truth.toml"
    truth_file.write_text(RIG)
    noisy = ("--params", str(truth_file), "--sensor-model", "--sensor-noise", str(NOISE_COUNTS))
    excite = ("excite", "--amplitude", "1.5", *noisy)
    for signal, seconds, name in (("prbs", "10", "excite.rrd"), ("multisine", "6", "held.rrd")):
        p = ctrlbox(
            *excite, "--signal", signal, "--duration", seconds, "--record", str(folder / name)
        )
        assert p.returncode == 0, p.stderr
    out = folder / "rig.toml"
    p = ctrlbox(
        "identify", str(folder / "excite.rrd"), "--out", str(out),
        "--validate", str(folder / "held.rrd"), "--json", timeout=600,
    )  # fmt: skip
    return folder, FurutaParams.preset(str(truth_file)), summary(p), out


def test_the_fit_recovers_the_rig_within_its_intervals(fitted):
    _, truth, result, _ = fitted
    estimates = result["estimates"]
    assert result["converged"]
    assert set(estimates) == {"Lp", "Lr", "Jr", "Jp", "km", "Dr", "Dp", "Cr", "Cp"}
    for name, e in estimates.items():
        true = getattr(truth, name)
        # every estimate within 4 of its standard deviations of the truth (95 % intervals are
        # 1.96: 4 leaves room for the nine of them at once, and fails a biased fit)
        assert abs(e["value"] - true) < 4 * e["std"], (name, e, true)
        assert e["std"] > 0
        if name in SHARP:
            assert abs(e["value"] - true) < 0.05 * true, (name, e["value"], true)
    # The residuals are the encoders' noise: the simulated noise plus quantization's 1/12 count²
    # (the sensor model's, written here from its definition, not read from the code).
    step = 2 * math.pi / truth.encoder_counts
    expected = step * math.sqrt(NOISE_COUNTS**2 + 1 / 12)
    assert result["sigma_rad"] == pytest.approx(expected, rel=0.1)
    corr = np.array(result["correlation"])
    assert corr.shape == (9, 9)
    assert np.allclose(np.diag(corr), 1.0) and np.allclose(corr, corr.T, atol=1e-9)
    assert 1 < result["fisher_condition"] < 1e12


def test_the_preset_reads_back_as_the_estimates_with_their_intervals(fitted):
    folder, _, result, out = fitted
    params = FurutaParams.preset(str(out))  # what --params rig.toml reads
    for name, e in result["estimates"].items():
        assert getattr(params, name) == pytest.approx(e["value"], rel=1e-12)
    # the scale and what was not estimated are the base preset's
    assert (params.Mp, params.g, params.Rm, params.Mr) == (0.024, 9.81, 8.4, 0.095)
    text = out.read_text()
    assert text.count("# estimated, 95 %: [") == 9 and "Mp = 0.024  # fixed" in text
    png, md = folder / "rig-fit.png", folder / "rig-fit.md"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    report = md.read_text()
    assert "Correlation matrix" in report and "Held-out logs" in report


def test_the_identified_model_predicts_the_held_out_log_and_the_nominal_one_does_not(fitted):
    _, _, result, _ = fitted
    (held,) = result["validation"]
    assert not held["upright"]
    ident, nominal = held["fit_percent"]["identified"], held["fit_percent"]["nominal"]
    assert min(ident) > 95, ident
    assert all(i > n + 20 for i, n in zip(ident, nominal, strict=True)), (ident, nominal)
    # 0.2 s ahead the identified model stays within a few encoder counts; the nominal one not
    step = 2 * math.pi / 2048
    assert max(held["horizon_rad"]["identified"]) < 3 * step
    assert min(held["horizon_rad"]["nominal"]) > 3 * max(held["horizon_rad"]["identified"])


def test_fixing_a_measured_length_holds_it_and_still_fits(fitted):
    folder = fitted[0]
    out = folder / "fixed.toml"
    p = ctrlbox(
        "identify", str(folder / "excite.rrd"), "--out", str(out), "--fix", "Lp=0.150",
        "--fix", "Cp=0", "--json", timeout=600,
    )  # fmt: skip
    result = summary(p)
    assert "Lp" not in result["estimates"] and "Cp" not in result["estimates"]
    params = FurutaParams.preset(str(out))
    assert params.Lp == 0.150 and params.Cp == 0.0
    # with the pendulum's dry friction held at 0 (wrong: it is 0.15 mN·m), the fit must explain
    # the loss otherwise: its residuals grow over the full fit's
    assert result["sigma_rad"] > fitted[2]["sigma_rad"]


def _silent_recording(path):
    from ctrlbox.recording import Recorder
    from ctrlbox.results import EpisodeResult

    T = 500
    episode = EpisodeResult(
        states=np.zeros((T + 1, 4)),
        estimates=np.zeros((T, 4)),
        actions=np.zeros(T),
        applied=np.zeros(T),
        rewards=np.zeros(T),
        modes=np.zeros(T, dtype=np.int64),
        mode_names=("idle",),
    )
    with Recorder(path) as recorder:
        recorder.log_episode(0, episode, 0)


@pytest.mark.parametrize(
    "case",
    ["no excitation", "truncated", "negative mass", "unknown fix", "infinite fix", "wrong suffix"],
)
def test_bad_input_is_refused_in_one_line_and_nothing_is_written(fitted, tmp_path, case):
    folder = fitted[0]
    log = folder / "excite.rrd"
    extra: list[str] = []
    if case == "no excitation":
        log = tmp_path / "still.rrd"
        _silent_recording(log)
        expect = "no excitation (the motor was not driven"
    elif case == "truncated":
        log = tmp_path / "cut.rrd"
        log.write_bytes((folder / "excite.rrd").read_bytes()[:4000])
        expect = "cut.rrd"
    elif case == "negative mass":
        bad = tmp_path / "bad.toml"
        bad.write_text("Mr = 0.1\nMp = -0.02\n")
        extra = ["--base", str(bad)]
        expect = "bad.toml:2: Mp must be > 0"
    elif case == "unknown fix":
        extra = ["--fix", "Lq=0.1"]
        expect = "unknown parameter; valid: g, Rm, km"
    elif case == "infinite fix":
        extra = ["--fix", "Lp=inf"]
        expect = "not a finite number"
    else:
        log = tmp_path / "run.csv"
        log.write_text("t,theta\n")
        expect = "unknown log type '.csv'; identify reads .rrd, .tlog"
    out = tmp_path / "rig.toml"
    p = ctrlbox("identify", str(log), "--out", str(out), *extra)
    assert p.returncode == 2, p.stderr
    assert expect in one_line_error(p)
    assert sorted(x.name for x in tmp_path.iterdir() if x.name.startswith("rig")) == []
