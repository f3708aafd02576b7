"""The excitation controller (ctrlbox/controllers/excite.py): each signal has the property it is
chosen for, checked on the signal itself, and runs through the normal loop, alone around hanging
or on top of the LQR around upright."""

from __future__ import annotations

import numpy as np
import pytest

from ctrlbox import FurutaModel
from ctrlbox.controllers.base import ControlContext, ControllerError
from ctrlbox.controllers.excite import ExcitationController, ExciteOptions, excitation
from ctrlbox.loop import simulate
from ctrlbox.registry import make_controller
from ctrlbox.tasks import get_task

DT = 0.004


def test_the_chirp_sweeps_its_band():
    """Zero crossings a second at the start and at the end of the sweep: 2 f_low and 2 f_high."""
    s = excitation(ExciteOptions(signal="chirp", f_low=1.0, f_high=20.0, period=20.0), DT)
    assert len(s) == 5000 and np.abs(s).max() == pytest.approx(1.0, abs=1e-6)

    def crossings_per_s(part):
        return np.count_nonzero(np.diff(np.sign(part)) != 0) / (len(part) * DT)

    start, end = s[:500], s[-250:]  # the first 2 s, the last 1 s (a log sweep: f(t) = 1·20^(t/20))
    assert crossings_per_s(start) == pytest.approx(2 * 1.07, rel=0.25)
    assert crossings_per_s(end) == pytest.approx(2 * 19.3, rel=0.1)


def test_the_prbs_is_a_maximum_length_sequence_of_two_levels():
    """±A only, and its periodic autocorrelation is N at lag 0 and −1 at every other lag (in bits):
    the white spectrum an identification wants."""
    opts = ExciteOptions(signal="prbs", amplitude=2.0, prbs_bits=7, prbs_hold=3)
    s = excitation(opts, DT)
    assert len(s) == 127 * 3 and set(np.unique(s)) == {-2.0, 2.0}
    bits = s[::3] / 2.0
    corr = np.array([np.dot(bits, np.roll(bits, k)) for k in range(127)])
    assert corr[0] == 127 and np.all(corr[1:] == -1)


def test_the_multisine_has_its_harmonics_only_and_a_low_crest_factor():
    opts = ExciteOptions(signal="multisine", amplitude=1.5, f_low=0.5, f_high=5.0, period=4.0)
    s = excitation(opts, DT)
    spectrum = np.abs(np.fft.rfft(s)) / len(s)
    freqs = np.fft.rfftfreq(len(s), DT)
    present = freqs[spectrum > 1e-9 * spectrum.max()]
    np.testing.assert_allclose(present, np.arange(2, 21) / 4.0)  # 0.5, 0.75, ... 5 Hz
    lines = spectrum[spectrum > 1e-9 * spectrum.max()]
    assert lines.max() / lines.min() == pytest.approx(1.0, abs=1e-9)  # equal amplitudes
    crest = np.abs(s).max() / np.sqrt(np.mean(s**2))
    assert np.abs(s).max() == pytest.approx(1.5) and crest < 2.0  # random phases: ~3 and up


@pytest.mark.parametrize(
    "options, message",
    [
        ({"f_low": 10.0, "f_high": 5.0}, "f_low (10 Hz) must be below f_high (5 Hz)"),
        ({"f_high": 200.0}, "below the control rate's Nyquist frequency, 125 Hz"),
        ({"signal": "multisine", "f_low": 0.3, "f_high": 0.4, "period": 1.0}, "no harmonic"),
        ({"amplitude": -1.0}, "amplitude"),
        ({"signal": "sine"}, "chirp, prbs, multisine"),
    ],
)
def test_bad_options_are_refused_in_one_line(options, message):
    ctx = ControlContext(model=FurutaModel(), dt=DT, task="stabilize")
    with pytest.raises(ControllerError) as refused:
        ExcitationController(ctx, **options)
    assert message in str(refused.value) and "\n" not in str(refused.value)


def test_around_hanging_the_command_is_the_signal_and_around_upright_the_lqr_plus_it():
    task = get_task("stabilize")
    model = FurutaModel()
    ctx = ControlContext(model=model, dt=task.dt, task=task.name)
    opts = {"signal": "prbs", "amplitude": 0.4, "prbs_bits": 6}
    hanging = simulate(ExcitationController(ctx, **opts), get_task("swingup"), 1, horizon=400)
    signal = excitation(ExciteOptions(**opts), task.dt)
    ep = hanging.episodes[0]
    np.testing.assert_array_equal(ep.actions, np.resize(signal, len(ep.actions)))
    upright = ExcitationController(ctx, around="upright", **opts)
    result = simulate(upright, task, 2, seed=0, batch_size=2)
    assert not any(e.terminated for e in result.episodes)  # the LQR holds through the signal
    lqr = make_controller("lqr", ctx)
    for e in result.episodes:
        lqr.reset(1)
        u_lqr = np.array([lqr(e.estimates[t][None])[0] for t in range(len(e.actions))])
        np.testing.assert_allclose(e.actions - u_lqr, np.resize(signal, len(e.actions)), atol=1e-12)


def test_the_excite_command_runs_the_controller_and_refuses_a_bad_signal_in_one_line(tmp_path):
    import json

    from clitools import ctrlbox, one_line_error

    rrd = tmp_path / "excite.rrd"
    p = ctrlbox(
        "excite", "--signal", "multisine", "--amplitude", "0.4", "--duration", "1",
        "--record", str(rrd), "--json",
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    assert summary["controller"] == "excite" and summary["steps"] == [250] and rrd.is_file()
    p = ctrlbox("excite", "--signal", "sine")
    assert p.returncode == 2 and "chirp, prbs, multisine" in one_line_error(p)
    p = ctrlbox("excite", "--around", "upright", "-o", "stabilizer=nope")
    assert p.returncode == 2 and "valid controllers" in one_line_error(p)


def test_the_seed_draws_the_sensor_noise_and_the_same_seed_repeats_it(tmp_path):
    """Repeated excitations of one rig differ only where the seed says (a coverage study of the
    identification's intervals needs independent noise on the same signal)."""
    from clitools import ctrlbox

    from ctrlbox.identify.logs import read_rrd

    def angles(seed: int, name: str) -> np.ndarray:
        rrd = tmp_path / name
        p = ctrlbox(
            "excite", "--signal", "prbs", "--amplitude", "0.5", "--duration", "0.4",
            "--sensor-model", "--sensor-noise", "0.5", "--seed", str(seed), "--record", str(rrd),
        )  # fmt: skip
        assert p.returncode == 0, p.stderr
        (segment,) = read_rrd(rrd)
        return np.column_stack([segment.theta, segment.alpha, segment.voltage])

    a, again, b = angles(1, "a.rrd"), angles(1, "again.rrd"), angles(2, "b.rrd")
    np.testing.assert_array_equal(a, again)
    np.testing.assert_array_equal(a[:, 2], b[:, 2])  # the same signal
    assert np.mean(a[:, :2] != b[:, :2]) > 0.3  # other noise: most readings differ
